"""``emu console``: the console's flags and its serve-until-Ctrl-C loop.

`add_console_arguments(parser)` declares the flags on a parser of the ``emu`` tree
(`cloning.app.cli`); `run_console(args)` turns them into a `ConsoleConfig`
(`cloning.console.session`), starts the server of `cloning.console.server` on 127.0.0.1
and serves until Ctrl-C. Also ``python -m cloning.console.commands ...``. See
docs/console.md.
"""

from __future__ import annotations

import argparse
import os
import sys

from cloning.console.server import make_server
from cloning.console.session import ConsoleConfig

__all__ = ["HelpFormatter", "add_console_arguments", "run_console"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """The help formatter of every ``emu`` parser (here, in the lowest package with a
    command line, so that `cloning.app.cli`'s tree and this module's own entry point share
    it): every flag's default in its help, except a default of None: such a flag (an
    override of a config, a setting that depends on another flag) says in its own help
    what it falls back to."""

    def _get_help_string(self, action):
        if action.default is None:
            return action.help
        return super()._get_help_string(action)


def add_console_arguments(parser: argparse.ArgumentParser) -> None:
    """`emu console` flags."""
    parser.add_argument("--port", type=int, default=8765, help="port on 127.0.0.1 (0 = any free port)")
    parser.add_argument("--out", default=None, metavar="DIR",
                        help="output folder (default: out/console, or out/human_eval with --evaluation)")
    parser.add_argument("--seed", type=int, default=None,
                        help="terrain seed (default: 1 = training terrains, or 2 = held-out terrains with --evaluation)")
    parser.add_argument("--evaluation", action="store_true",
                        help="Human Expert evaluation mode: at most 2 consecutive reversing actions; "
                             "runs go to <out>/evaluation/")
    parser.add_argument("--step-budget", type=int, default=ConsoleConfig.max_steps,
                        help="control cycles (atomic actions) per run")
    parser.add_argument("--max-steps", dest="step_budget", type=int, default=argparse.SUPPRESS,
                        help=argparse.SUPPRESS)  # the old spelling of --step-budget
    parser.add_argument("--verbose", action="store_true", help="log every request")


def run_console(args: argparse.Namespace) -> int:
    """`emu console`: serve until Ctrl-C; 0, or 2 on bad settings or a port in use."""
    out = args.out or ("out/human_eval" if args.evaluation else "out/console")
    seed = args.seed if args.seed is not None else (2 if args.evaluation else 1)
    try:
        cfg = ConsoleConfig(out=out, seed=seed, evaluation=args.evaluation, max_steps=args.step_budget)
        srv = make_server(cfg, args.port, args.verbose)
    except (ValueError, OSError) as e:
        print(f"emu console: {e}", file=sys.stderr)
        return 2
    host, port = srv.server_address[:2]
    print(f"emu console ({cfg.mode}, seed {seed}): http://{host}:{port}/  recording to {os.path.abspath(out)}",
          flush=True)
    try:
        srv.serve_forever()
    except KeyboardInterrupt:
        print("\nemu console: stopped (unfinished runs stay in partial/, marked incomplete)")
    finally:
        srv.server_close()
    return 0


if __name__ == "__main__":  # the same command without the `emu` tree
    _parser = argparse.ArgumentParser(prog="python -m cloning.console.commands", description=__doc__.splitlines()[0],
                                      formatter_class=HelpFormatter)
    add_console_arguments(_parser)
    sys.exit(run_console(_parser.parse_args()))
