"""Evaluation episodes on many workers (issue 18): the episodes of one controller cut into
contiguous parts [a, b), each run by a Ray worker or a local worker process
(`search.distributed.compute_parts`: the workers, faults and progress of `emu instruct
--ray/--workers`), the parts' `EpisodeResults` put back together in order.

The result equals, array for array, the single-process run
``run_episodes(controller, make_backend(backend, terrains), arange(N), config,
sense=make_sensor(terrains, cell, seed))``: episode e's simulator keys depend only on
(config.seed, cycle, e) (`run_episodes`' ``first_episode``), its sensor noise only on
(seed, e, cycle), the native backend steps each robot on its own, and every controller
here acts on each robot from that robot's observations alone. Each worker builds the
backend from the terrains' specs (`emu_mjx.build_terrain`, as the pipeline does).
"""

from __future__ import annotations

import pickle
import time
from typing import Iterator

import numpy as np

from cloning.evaluate.harness import EpisodeConfig, EpisodeResults, run_episodes
from emu_mjx.sensors import SENSOR_CELL

__all__ = ["run_episodes_sharded", "part_sensor_noise"]


def part_sensor_noise(seed: int, first: int):
    """`make_sensor`'s ``rng`` for a part of episodes starting at episode ``first``: a
    function (b, t) -> the `numpy.random.Generator` of SeedSequence([seed, first + b, t]),
    the noise that episode first + b draws at cycle t in the single-process run
    (``make_sensor(terrains, cell, seed)``), though it is the part's b-th episode."""
    return lambda b, t: np.random.default_rng(np.random.SeedSequence([seed, first + b, t]))


class _EpisodeTask:
    """The worker side (`search.distributed` builds it in each worker): the terrains'
    backend built once, then each part's episodes with the single-process harness.

    controller: the controller (picklable); specs: (T,) `TerrainSpec`s of the terrains;
    terrain_index: (N,) terrain of each episode; backend, backend_kw: `emu_mjx.make_backend`'s
    name and speed-only arguments; robot, physics: the simulated robot's and physics'
    parameters; config: the episodes' settings; sensor_cell, sensor_seed: `make_sensor`'s
    cell (m) and seed; ranges: part -> (a, b) of episodes; record_states: `run_episodes`' flag.
    """

    def __init__(self, controller, specs, terrain_index, backend: str, backend_kw: dict, robot, physics,
                 config: EpisodeConfig, sensor_cell: float, sensor_seed: int, ranges: list, record_states: bool):
        from emu_mjx import build_terrain, make_backend

        self.terrains = [build_terrain(s) for s in specs]
        self.backend = make_backend(backend, self.terrains, robot, physics, **backend_kw)
        self.terrain_index = np.asarray(terrain_index, np.int64)
        self.controller, self.config, self.ranges, self.record_states = controller, config, ranges, record_states
        self.sensor_cell, self.sensor_seed = sensor_cell, sensor_seed

    def run(self, parts: list[int]) -> Iterator[tuple]:
        """Yields ("part", p, EpisodeResults of part p, counters) per part, then ("end", {})."""
        from cloning.evaluate.cloned import make_sensor

        for p in parts:
            a, b = self.ranges[p]
            t0 = time.perf_counter()
            sense = make_sensor(self.terrains, cell=self.sensor_cell, rng=part_sensor_noise(self.sensor_seed, a)) \
                if self.controller.needs_frames else None
            r = run_episodes(self.controller, self.backend, self.terrain_index[a:b], self.config, sense=sense,
                             record_states=self.record_states, first_episode=a)
            yield "part", p, r, {"steps": int(r.steps.sum()), "busy_s": time.perf_counter() - t0}
        yield "end", {}


def run_episodes_sharded(controller, terrains, config: EpisodeConfig = EpisodeConfig(), *, scale,
                         terrain_index=None, backend: str = "native", robot=None, physics=None,
                         sensor_cell: float = SENSOR_CELL, sensor_seed: int | None = None,
                         record_states: bool = False, parts: int | None = None,
                         progress: bool = False) -> EpisodeResults:
    """One episode of `controller` per entry of `terrain_index` (default: episode i on
    terrain i), on the workers `scale` names (a `search.distributed.Scale`); equal to the
    single-process run (module docstring) with the same `terrain_index`.

    Args:
      controller: a picklable controller (`cloning.evaluate.controllers.Controller`; not one
        holding a backend, such as the A* oracle).
      terrains: (T,) `Terrain`s with their specs.
      config: the episodes' settings (simulator key seed, step budget, stuck rule).
      terrain_index: (N,) index into `terrains` of each episode's terrain (None: arange(T)).
      backend: "native" or "mjx", built on each worker.
      robot, physics: the `RobotParams` / `PhysicsParams` the workers simulate (None: the
        nominal ones), e.g. a calibrated robot or a reality proxy's hidden ones.
      sensor_cell, sensor_seed: the sensing function's cell (m) and noise seed (None:
        config.seed, as the pipeline's evaluation uses).
      record_states: keep every cycle's rest state (`run_episodes`).
      parts: parts the episodes are cut into (None: two per worker, so a lost worker
        loses little and a slow one holds up little).
      progress: a bar over the episodes, per part finished.
    Raises `search.distributed.WorkerFailed` when a part or a worker keeps failing.
    """
    from search.distributed import compute_parts, split_ranges

    if not len(terrains):
        raise ValueError("terrains: expected at least one terrain to run an episode on")
    try:
        pickle.dumps(controller)
    except Exception as e:
        raise ValueError(f"controller: {getattr(controller, 'name', controller)!r} cannot be sent to workers "
                         f"({type(e).__name__}: {e}); run it with run_episodes in this process") from None
    from emu_mjx import PhysicsParams, RobotParams

    index = np.arange(len(terrains)) if terrain_index is None else np.asarray(terrain_index, np.int64)
    if index.ndim != 1 or not len(index) or index.min() < 0 or index.max() >= len(terrains):
        raise ValueError(f"terrain_index: expected a non-empty (N,) array of indices into the {len(terrains)} "
                         f"terrains, got shape {index.shape}" + (f", values {index.min()}..{index.max()}" if index.size else ""))
    ranges = split_ranges(len(index), scale, parts)
    specs = [t.spec for t in terrains]
    seed = config.seed if sensor_seed is None else sensor_seed
    robot, physics = robot or RobotParams(), physics or PhysicsParams()

    def kwargs(backend_kw: dict) -> dict:
        return {"controller": controller, "specs": specs, "terrain_index": index, "backend": backend,
                "backend_kw": backend_kw, "robot": robot, "physics": physics, "config": config,
                "sensor_cell": sensor_cell, "sensor_seed": seed, "ranges": ranges, "record_states": record_states}

    out = compute_parts(f"{__name__}:_EpisodeTask", kwargs, {p: b - a for p, (a, b) in enumerate(ranges)}, scale,
                        mjx=backend == "mjx", what="evaluate", unit="episode", progress=progress)
    return EpisodeResults.concatenate(out[p] for p in range(len(ranges)))
