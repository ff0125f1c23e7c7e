"""``emu instruct``: the flags of a batch run of the autonomous instructor.

`add_instruct_arguments(parser)` declares them on a parser of the ``emu`` tree
(`cloning.app.cli`); `run_instruct(args)` maps them onto an `InstructorConfig` and a
`search.distributed.Scale` (`scale_from_args`) and runs `search.batch.run_batch`. Also
``python -m cloning.app.instruct_commands ...`` (the same flags, without the ``emu`` tree).
"""

from __future__ import annotations

import argparse
import sys

from cloning.app.sim_commands import BACKENDS, check_count
from cloning.console.commands import flag_named
from search.batch import TERRAIN_KINDS, run_batch

__all__ = ["add_instruct_arguments", "run_instruct", "scale_from_args"]


def add_instruct_arguments(parser: argparse.ArgumentParser) -> None:
    """`emu instruct` flags (defaults of the search from `SearchConfig`)."""
    from search.astar import SearchConfig

    search = SearchConfig()
    parser.add_argument("--terrains", type=int, required=True, help="random terrains to demonstrate on")
    parser.add_argument("--seed", type=int, required=True, help="seed of the terrains and the searches")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (manifest.json, shards/)")
    parser.add_argument("--backend", choices=BACKENDS, default="native",
                        help="physics backend: native (MuJoCo C, CPU) or mjx (JAX, GPU)")
    parser.add_argument("--shard-size", type=int, default=8, help="terrains per shard file")
    parser.add_argument("--pool", type=int, default=None,
                        help="terrains searched together; changes only speed (default: native 4, mjx 256)")
    parser.add_argument("--batch-nodes", type=int, default=search.batch_nodes,
                        help="K, frontier nodes per search per backend call")
    parser.add_argument("--max-expansions", type=int, default=search.max_expansions,
                        help="node budget of one 1 m search")
    parser.add_argument("--heuristic-weight", type=float, default=search.heuristic_weight,
                        help="w of weighted A* (f = g + w h; path cost <= w x optimal; 1 = optimal A*)")
    parser.add_argument("--batch-growth", type=float, default=search.batch_growth,
                        help="a search that has expanded e nodes pops max(K, min(C, G x e)) per call "
                             "(search.astar.round_nodes); 0: always K")
    parser.add_argument("--max-batch-nodes", type=int, default=search.max_batch_nodes,
                        help="C, the most nodes one search pops per call under --batch-growth")
    parser.add_argument("--terrain-kind", choices=TERRAIN_KINDS, default="sequence",
                        help="sequence: random 3.3 m Irregular sequences; small: 0.3 m fields of low blocks (tests)")
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar; a line of counters to stderr every 30 s instead")
    scale = parser.add_argument_group("scale-out (search.distributed; the same shard files as one process)")
    scale.add_argument("--ray", metavar="auto|ADDRESS", default=None,
                       help="hand shards to Ray workers: auto (the cluster this machine is in, else a local one) or "
                            "a cluster address; needs the ray extra")
    scale.add_argument("--workers", type=int, default=None, metavar="N",
                       help="workers: with --ray default one per GPU (mjx) or per CPU; without it, this many local "
                            "worker processes")
    scale.add_argument("--devices", metavar="all|LIST", default=None,
                       help="without Ray: one worker process per GPU of this host (all, or ids such as 0,1,3)")
    scale.add_argument("--workers-per-device", type=int, default=1, help="worker processes per GPU with --devices")
    scale.add_argument("--max-retries", type=int, default=2,
                       help="times a lost shard is redone (and a worker restarted) before the run stops with an error")


def scale_from_args(args: argparse.Namespace):
    """The `search.distributed.Scale` of `emu instruct`'s --ray, --workers, --devices,
    --workers-per-device and --max-retries flags (--devices all:
    `search.distributed.visible_gpus`)."""
    from search.distributed import Scale, visible_gpus

    devices = None
    if args.devices is not None:
        devices = visible_gpus() if args.devices == "all" else tuple(d.strip() for d in args.devices.split(","))
        if not devices:
            raise ValueError("devices: 'all' found no GPU (CUDA_VISIBLE_DEVICES is unset and nvidia-smi lists none)")
    return Scale(ray=args.ray, workers=args.workers, devices=devices, workers_per_device=args.workers_per_device,
                 max_retries=args.max_retries)


def run_instruct(args: argparse.Namespace) -> int:
    """`emu instruct`: `run_batch` from the flags, then one line of totals; 2 (one line on
    stderr) on bad input, a folder in use or holding another run, or a file error; 1 (one
    line) when a scale-out worker kept failing (`search.distributed.WorkerFailed`)."""
    from search.astar import SearchConfig
    from search.instructor import InstructorConfig

    failures: tuple = ()
    try:
        if args.pool is not None:
            check_count(args.pool, "--pool")
        check_count(args.workers_per_device, "--workers-per-device")  # checked here even where unused (no --devices)
        check_count(args.max_retries, "--max-retries", 0)
        cfg = InstructorConfig(search=SearchConfig(batch_nodes=args.batch_nodes, max_expansions=args.max_expansions,
                                                   heuristic_weight=args.heuristic_weight,
                                                   batch_growth=args.batch_growth, max_batch_nodes=args.max_batch_nodes))
        scale = None
        if args.ray is not None or args.workers is not None or args.devices is not None:
            from search.distributed import WorkerFailed

            scale, failures = scale_from_args(args), (WorkerFailed,)
        s = run_batch(args.out, args.terrains, args.seed, args.backend, args.shard_size, args.pool, cfg,
                      args.terrain_kind, progress=not args.no_progress, scale=scale)
    except ValueError as e:  # a config's own check names its field: the flag goes in front
        print(f"emu instruct: error: {flag_named(str(e), vars(args))}", file=sys.stderr)
        return 2
    except failures as e:
        print(f"emu instruct: error: {e}", file=sys.stderr)
        return 1
    except OSError as e:  # --out a file, an unwritable folder, a full disk
        print(f"emu instruct: error: out: {e.filename or args.out!r}: {e.strerror}", file=sys.stderr)
        return 2
    print(f"terrains solved {s['solved']}/{s['terrains']}, nodes expanded {s['expansions']}, "
          f"rollouts {s['rollouts']}, steps {s['steps']} ({s['examples_0.5_1m']} with a 0.5-1 m footprint), "
          f"wall time {s['wall_s']:.1f} s (this session: {s['session']['terrains']} terrains)")
    return 0


if __name__ == "__main__":  # the same command without the `emu` tree (benchmarks/device_run.sh)
    from cloning.console.commands import HelpFormatter

    _parser = argparse.ArgumentParser(prog="python -m cloning.app.instruct_commands",
                                      description=__doc__.splitlines()[0], formatter_class=HelpFormatter)
    add_instruct_arguments(_parser)
    sys.exit(run_instruct(_parser.parse_args()))
