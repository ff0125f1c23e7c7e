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
import re
import sys

from cloning.console.server import make_server
from cloning.console.session import ConsoleConfig

__all__ = ["DeprecatedAlias", "HelpFormatter", "add_console_arguments", "flag_named", "run_console"]


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """The help formatter of every ``emu`` parser (here, in the lowest package with a
    command line, so that `cloning.app.cli`'s tree and this module's own entry point share
    it): every flag's default in its help, as the user would type it (a tuple as a comma
    list, ``1,0.8``; a pair of numbers as two, ``0.5 1.0``), except where the help already
    says its default, the default is None (such a flag, an override of a config or a
    setting that depends on another flag, says in its own help what it falls back to) or
    an on/off switch is off."""

    def _get_help_string(self, action):
        if action.default is None or action.default is argparse.SUPPRESS or "(default:" in (action.help or ""):
            return action.help
        if action.default is False and action.nargs == 0:  # a switch, off unless given
            return action.help
        if isinstance(action.default, (tuple, list)):
            sep = " " if action.nargs not in (None, "?") else ","
            shown = sep.join(f"{v:g}" if isinstance(v, float) else str(v) for v in action.default) or "none"
            return f"{action.help} (default: {shown.replace('%', '%%')})"
        return super()._get_help_string(action)


class DeprecatedAlias(argparse.Action):
    """A flag's old spelling, kept for scripts: hidden from the help, it sets the new flag's
    setting (``dest``) and says once on stderr which spelling to use (``new``)."""

    def __init__(self, option_strings, dest, new: str, **kwargs):
        kwargs.setdefault("help", argparse.SUPPRESS)
        kwargs.setdefault("default", argparse.SUPPRESS)
        super().__init__(option_strings, dest, **kwargs)
        self.new = new

    def __call__(self, parser, namespace, values, option_string=None):
        old = option_string or f"a bare {self.metavar or self.dest.upper()}"  # a positional's old place
        print(f"{parser.prog}: warning: {old} is deprecated; use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, values)


def flag_named(message: str, dests, aliases: dict[str, str] | None = None) -> str:
    """A bad-value message that names the flag which set it: ``Owner.field: ...`` (a
    config's own check) becomes ``--flag: Owner.field: ...``, a bare ``field: ...``
    becomes ``--flag: ...``, where field is one of ``dests`` (the command's flag settings:
    the flag is ``--`` + field with - for _) or a key of ``aliases`` (field -> flag, where
    the two spellings differ). Other messages, and those that start with a flag already,
    are returned unchanged."""
    m = re.match(r"((?:[A-Za-z_]\w*\.)*)([A-Za-z_]\w*):", message)
    if m is None:
        return message
    owner, field = m.groups()
    flag = (aliases or {}).get(field) or ("--" + field.replace("_", "-") if field in set(dests) else None)
    if flag is None:
        return message
    return f"{flag}: {message}" if owner else flag + message[m.end(2):]  # a bare field: the flag in its place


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
    parser.add_argument("--max-steps", dest="step_budget", type=int, action=DeprecatedAlias, new="--step-budget")
    parser.add_argument("--verbose", action="store_true", help="log every request")


def run_console(args: argparse.Namespace) -> int:
    """`emu console`: serve until Ctrl-C; 0, or 2 on bad settings or a port in use."""
    out = args.out or ("out/human_eval" if args.evaluation else "out/console")
    seed = args.seed if args.seed is not None else (2 if args.evaluation else 1)
    try:
        cfg = ConsoleConfig(out=out, seed=seed, evaluation=args.evaluation, max_steps=args.step_budget)
        srv = make_server(cfg, args.port, args.verbose)
    except ValueError as e:
        print(f"emu console: error: {flag_named(str(e), vars(args), {'max_steps': '--step-budget'})}", file=sys.stderr)
        return 2
    except OSError as e:
        print(f"emu console: error: {e}", file=sys.stderr)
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
