"""The paper's A* controller on the robot's own map: weighted A* over teleported rollouts on
a terrain built each cycle from the fused world model.

Each control cycle, for every robot with a frame:

1. the frame is fused into the robot's world model (`cloning.core.world_model.update`, the
   store the features are made from: 1.92 m x 1.92 m of 1 cm cells around the robot,
   heights above the robot's base plane, NaN = never observed);
2. a *map terrain* of ``MapConfig.block_width`` blocks (10 cm, aligned with the world
   grid: a robot told it drives on a NIST-style stepfield knows the block size) is built
   from the store (`map_blocks`): a block is *known* where at least ``min_known`` of its
   store cells were observed, and its height is the median of their heights; an
   *unknown* block follows the stated rule ``MapConfig.unknown``:

   - ``"flat"``: flat ground at the robot's own level (0 above its base plane);
   - ``"pessimistic"``: a wall ``wall_height`` (0.30 m) above the robot's level, which
     no action climbs, so the planner keeps to what it has seen;

   in both, an unknown block under the chassis (centre within ``footprint_radius`` of the
   tracked pose) is the robot's level: it stands there. The map spans ``behind`` m behind
   and ``ahead`` m ahead of the robot and the corridor plus ``side_margin`` m across;
   heights are shifted so the lowest block is at 0 (terrain heights are >= 0);
3. a planning backend is built on the map terrains of all active robots (one per robot),
   the robot is teleported onto its map at its *tracked* pose (the frame's position
   tracker reading, never the simulator's state) and settles, and the oracle's ladder of
   weighted A* searches (`search.oracle.ladder_search`: 1 m with 150 node expansions,
   then 0.4 m with 50; best progress 0.15 m, i.e. weight 2) runs from there, batched over
   robots (`search.multiplexer.Multiplexer`); goal lines and x limits are those of the map
   padded to the longest active map (as a native backend's stacked grid is);
4. the first action of the found path is taken (forward where every rung fails).

So the planner is the A* oracle's (`search.oracle.AStarOracle`), with the same
physics model, keys and budgets, but on the terrain the robot has sensed instead of the
true one, and from its own pose estimate.

Backends (`MapAStar.backend`): ``"native"`` (default) builds a native MuJoCo backend on
the active maps each cycle (cheap next to the searches). ``"mjx"`` plans on MJX without
a compile per cycle: the map grids are padded with floor (0 m; off-grid is floor in the
physics too) to one shape (the largest map `MapConfig` can give for the corridor's
width) in one slot per robot of the episode batch (robot i in slot i), so the
controller builds one `emu_mjx.sim_mjx.MjxBackend` (blocks) on its first cycle, kept in
the controller's own `CompiledCache` by (slots, ny, nx), and each cycle swaps in the new
maps (`MjxBackend.with_terrains`: the grids are arguments of its compiled rollout).
Compiles then happen only for new rollout batch sizes; ``OracleConfig.chunk`` (every
backend call exactly that many rollouts, e.g. 8 x ``batch_nodes``) makes that one.

As an instructor (`MapAStarInstructor`, registered as "map_astar" in `search.instructors`
when this module is imported, as `cloning.evaluate` does): one robot on one terrain,
stepped by `search.oracle.control_episode` (the oracle instructor's step loop and keys),
planning each step on the map fused from the frame sensed at its rest state.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cloning.core import features as F
from cloning.core import world_model as W
from emu_mjx.compiled import CompiledCache
from emu_mjx.sensors import SENSOR_CELL
from search.instructors import register_instructor

__all__ = ["MapConfig", "MapBlocks", "MapAStar", "MapAStarState", "MapAStarInstructor", "map_blocks", "map_grid_shape",
           "map_terrain", "UNKNOWN_RULES", "PLANNING_BACKENDS"]

UNKNOWN_RULES = ("flat", "pessimistic")
PLANNING_BACKENDS = ("native", "mjx")
_EPS = 1e-9
_CLEARANCE = 0.3  # m between a goal line and the map's far edge (more than the robot's half length)


@dataclasses.dataclass(frozen=True)
class MapConfig:
    """How the map terrain is built from the world store (module docstring).

    unknown: rule for unknown blocks, one of `UNKNOWN_RULES`. block_width: m, the map's
    blocks (the physics cell of the planning backend). min_known: fraction of a block's
    store cells that must be observed for it to be known. wall_height: m above the
    robot's level, a pessimistic unknown block. behind, ahead, side_margin: m the map
    spans behind, ahead of the robot and beyond the corridor's edges. footprint_radius:
    m, unknown blocks whose centre is this near the robot take its level.
    """

    unknown: str = "flat"
    block_width: float = 0.1
    min_known: float = 0.25
    wall_height: float = 0.30
    behind: float = 0.6
    ahead: float = 1.6
    side_margin: float = 0.3
    footprint_radius: float = 0.25

    def __post_init__(self):
        if self.unknown not in UNKNOWN_RULES:
            raise ValueError(f"MapConfig.unknown: expected one of {UNKNOWN_RULES}, got {self.unknown!r}")
        for name in ("block_width", "wall_height", "behind", "ahead"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"MapConfig.{name}: expected a number > 0 (m), got {v!r}")
        for name in ("side_margin", "footprint_radius"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"MapConfig.{name}: expected a number >= 0 (m), got {v!r}")
        if not 0.0 < self.min_known <= 1.0:
            raise ValueError(f"MapConfig.min_known: expected a fraction in (0, 1], got {self.min_known!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class MapBlocks:
    """A map as blocks: blocks (ny, nx) float32 m >= 0 (rows = y, columns = x, as
    `emu_mjx.terrain.Terrain.blocks`), block_width m, origin (x, y) m of block [0, 0]'s
    corner, known (ny, nx) bool, level: m, the robot's own ground (its base plane) in the
    map's heights."""

    blocks: np.ndarray
    block_width: float
    origin: tuple[float, float]
    known: np.ndarray
    level: float


def _grouped_median(ids: np.ndarray, h: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(median (n,) float64, NaN where empty; count (n,) int) of the values h grouped by ids in [0, n)."""
    order = np.lexsort((h, ids))
    hs = h[order]
    count = np.bincount(ids, minlength=n)
    start = np.cumsum(count) - count
    med = np.full(n, np.nan)
    has = count > 0
    lo, hi = start[has] + (count[has] - 1) // 2, start[has] + count[has] // 2
    med[has] = 0.5 * (hs[lo] + hs[hi])
    return med, count


def map_blocks(heights, x0: float, y0: float, cell: float, pose, corridor_y, config: MapConfig = MapConfig()) -> MapBlocks:
    """The map terrain's blocks from a world store in world order (`world_model.store_heights`):
    heights (n, n) m above the robot's base plane, NaN = unobserved, heights[a, b] the cell
    with corner (x0 + a cell, y0 + b cell); pose (3,) the robot's tracked x, y (m), yaw;
    corridor_y (2,) its y_min, y_max (m). Rules: module docstring and `MapConfig`."""
    cfg = config
    h = np.asarray(heights, np.float64)
    bw = float(cfg.block_width)
    px, py = float(pose[0]), float(pose[1])
    ox = math.floor((px - cfg.behind) / bw + _EPS) * bw
    oy = math.floor((float(corridor_y[0]) - cfg.side_margin) / bw + _EPS) * bw
    nx = int(math.ceil((px + cfg.ahead - ox) / bw - _EPS))
    ny = int(math.ceil((float(corridor_y[1]) + cfg.side_margin - oy) / bw - _EPS))
    cx = x0 + (np.arange(h.shape[0]) + 0.5) * cell
    cy = y0 + (np.arange(h.shape[1]) + 0.5) * cell
    j = np.floor((cx - ox) / bw + _EPS).astype(np.int64)[:, None]
    i = np.floor((cy - oy) / bw + _EPS).astype(np.int64)[None, :]
    ok = np.isfinite(h) & (j >= 0) & (j < nx) & (i >= 0) & (i < ny)
    ids = np.broadcast_to(i * nx + j, h.shape)[ok]
    med, count = _grouped_median(ids, h[ok], ny * nx)
    known = (count >= cfg.min_known * (bw / cell) ** 2).reshape(ny, nx)
    bx = ox + (np.arange(nx) + 0.5) * bw
    by = oy + (np.arange(ny) + 0.5) * bw
    under = np.hypot(bx[None, :] - px, by[:, None] - py) <= cfg.footprint_radius
    rule = 0.0 if cfg.unknown == "flat" else float(cfg.wall_height)
    level = np.where(known, med.reshape(ny, nx), np.where(under, 0.0, rule))
    shift = max(0.0, -float(level.min()))
    return MapBlocks((level + shift).astype(np.float32), bw, (ox, oy), known, shift)


def map_grid_shape(config: MapConfig, corridor_width: float) -> tuple[int, int]:
    """(ny, nx): the largest block grid `map_blocks` builds with `config` for a corridor
    ``corridor_width`` m wide, wherever the robot is (the map's origin snaps down to the
    block grid, so at most one block more than the span in each direction)."""
    bw = float(config.block_width)
    nx = math.ceil((config.behind + config.ahead) / bw - _EPS) + 1
    ny = math.ceil((float(corridor_width) + 2 * config.side_margin) / bw - _EPS) + 1
    return int(ny), int(nx)


def _slot_batch(terrains: list, slots: np.ndarray, n_slots: int, shape: tuple[int, int]):
    """A `TerrainBatch` of ``n_slots`` terrains of blocks (n_slots, ny, nx) = shape: slot
    slots[j] holds terrains[j], its grid padded with floor (0 m); the other slots repeat
    terrains[0] (no search uses them)."""
    from emu_mjx.sim import TerrainBatch

    per_slot = [terrains[0]] * n_slots
    for j, i in enumerate(slots):
        per_slot[int(i)] = terrains[j]
    tb = TerrainBatch.from_terrains(per_slot)
    blocks = np.zeros((n_slots, *shape), np.float32)
    blocks[:, : tb.blocks.shape[1], : tb.blocks.shape[2]] = tb.blocks
    return dataclasses.replace(tb, blocks=blocks)


def _x_limits(maps: list) -> list[tuple[float, float]]:
    """(x_min, x_max) m of each map on the active maps' common grid: its origin and the
    longest active map's length (the extent of a native backend's stacked maps)."""
    nx = max(m.blocks.shape[1] for m in maps)
    return [(float(m.origin[0]), float(m.origin[0]) + nx * m.block_width) for m in maps]


def map_terrain(mb: MapBlocks, corridor_y, pose):
    """An `emu_mjx.terrain.Terrain` of the map's blocks (corridor `corridor_y` (2,) m, start
    at `pose` (3,)), for a simulation backend."""
    from emu_mjx import Corridor, Terrain, TerrainSpec

    ny, nx = mb.blocks.shape
    width = mb.block_width
    spec = TerrainSpec(kind="grid", block_width=width, heights=mb.blocks.astype(np.float64),
                       flat_before=0.0, flat_after=0.0)
    x_end = mb.origin[0] + nx * width
    corridor = Corridor(x_start=mb.origin[0], x_end=x_end, y_min=float(corridor_y[0]), y_max=float(corridor_y[1]))
    return Terrain(blocks=mb.blocks, block_width=width, origin=mb.origin, corridor=corridor,
                   start=(float(pose[0]), float(pose[1]), float(pose[2])), spec=spec)


@dataclasses.dataclass(frozen=True)
class MapAStarState:
    """The state of B robots: worlds (B `WorldState`, each robot's fused store) and per-robot
    counters over the episode, (B,) int64: searches run, searches that failed (fallback
    taken), node expansions."""

    worlds: tuple
    searches: np.ndarray
    fallbacks: np.ndarray
    expansions: np.ndarray


@dataclasses.dataclass(frozen=True, eq=False)
class MapAStar:
    """The A* controller on the robot's own map, batched (module docstring).

    Attributes:
      map: how the map terrain is built (`MapConfig`; its ``unknown`` rule names it).
      oracle: the search settings, the A* oracle's by default (`search.oracle.OracleConfig`:
        ladder, weighted A*, fallback action, key seed).
      nthread: threads of the native planning backend (None: all cores).
      backend: the planning backend, one of `PLANNING_BACKENDS` (module docstring,
        "Backends"): "native" (default) or "mjx" (one compiled MJX backend per episode
        batch size and map shape, the maps swapped in each cycle).
      feature_params: the world model's settings (those of the features).
      sensor_params: the imager's (None: `emu_mjx.sensors.SensorParams()`).
    """

    map: MapConfig = MapConfig()
    oracle: object = None  # search.oracle.OracleConfig; None = its defaults
    nthread: int | None = None
    backend: str = "native"
    feature_params: F.FeatureParams = F.FeatureParams()
    sensor_params: object = None
    name: str = "A* on its map"
    needs_frames: bool = True

    def __post_init__(self):
        from cloning.evaluate.learner_controller import camera_of
        from search.oracle import OracleConfig

        if self.oracle is None:
            object.__setattr__(self, "oracle", OracleConfig())
        if not isinstance(self.oracle, OracleConfig):
            raise ValueError(f"MapAStar.oracle: expected an OracleConfig, got {type(self.oracle).__name__}")
        if self.backend not in PLANNING_BACKENDS:
            raise ValueError(f"MapAStar.backend: expected one of {PLANNING_BACKENDS}, got {self.backend!r}")
        if self.backend == "mjx":
            _require_block_windows(self.map.block_width)
        object.__setattr__(self, "_cam", camera_of(self.sensor_params))
        object.__setattr__(self, "_planners", CompiledCache(max_size=2))  # (slots, ny, nx) -> MjxBackend

    def reset(self, batch: int) -> MapAStarState:
        z = lambda: np.zeros(batch, np.int64)  # noqa: E731
        return MapAStarState(tuple(W.init_state(self.feature_params.world, np) for _ in range(batch)), z(), z(), z())

    def maps(self, state: MapAStarState, obs) -> tuple[MapAStarState, list[int], list]:
        """Fuse the frames: (new state, the robots with a usable frame, their `MapBlocks`)."""
        worlds = list(state.worlds)
        wp = self.feature_params.world
        active, maps = [], []
        for i, fr in enumerate(obs.frames):
            if fr is None:
                continue
            worlds[i] = W.update(worlds[i], fr, self._cam, wp, np)
            pose = np.asarray(fr.pose, np.float64)
            if not (np.all(np.isfinite(pose)) and bool(worlds[i].started)):
                continue  # no pose to plan from: the fallback action
            h, x0, y0 = W.store_heights(worlds[i], wp, np)
            maps.append(map_blocks(h, float(x0), float(y0), wp.world_cell, pose, np.asarray(fr.goal)[:2], self.map))
            active.append(i)
        return dataclasses.replace(state, worlds=tuple(worlds)), active, maps

    def act(self, state: MapAStarState, obs) -> tuple[np.ndarray, MapAStarState]:
        """(actions (B,) int32, new state); the fallback action for a robot without a usable frame."""
        actions, state, _ = self.plan(state, obs)
        return actions, state

    def plan(self, state: MapAStarState, obs) -> tuple[np.ndarray, MapAStarState, dict]:
        """`act`, and what each robot's search found: (actions (B,) int32, new state, {robot b:
        (`search.astar.SearchResult` of its last rung, rungs run, node expansions in all)} of
        the robots that planned this cycle (those with a usable frame))."""
        from search.multiplexer import Multiplexer
        from search.oracle import first_actions, ladder_search, oracle_keys

        cfg = self.oracle
        B = len(state.worlds)
        actions = np.full(B, cfg.fallback_action, np.int32)
        state, active, maps = self.maps(state, obs)
        if not active:
            return actions, state, {}
        poses = np.array([np.asarray(obs.frames[i].pose, np.float64) for i in active])
        corridors = [np.asarray(obs.frames[i].goal)[:2] for i in active]
        terrains = [map_terrain(m, c, p) for m, c, p in zip(maps, corridors, poses)]
        backend, slots, chunked = self._planning_backend(terrains, maps, corridors, active, B)
        keys = oracle_keys(cfg.seed, int(getattr(obs, "step", 0)), np.asarray(active))
        starts = backend.teleport(slots, poses, keys).state
        mux = Multiplexer(backend, pad=False if chunked else None)
        for j, (x0, x1) in enumerate(_x_limits(maps)):
            x_end = x1 - _CLEARANCE  # goal lines keep the whole robot on the map
            mux.add(j, ladder_search(int(slots[j]), starts[[j]], float(poses[j, 0]), x_end, keys[j], cfg, (x0, x1)))
        while len(mux):
            mux.step()
        done = [mux.finished[j] for j in range(len(active))]
        acts, failed = first_actions([d[0] for d in done], cfg.fallback_action)
        actions[active] = acts
        add = lambda a, v: a + np.bincount(active, weights=v, minlength=B).astype(np.int64)  # noqa: E731
        return actions, dataclasses.replace(
            state, searches=add(state.searches, np.ones(len(active))), fallbacks=add(state.fallbacks, failed * 1.0),
            expansions=add(state.expansions, np.array([d[2] for d in done], float))), dict(zip(active, done))

    def _planning_backend(self, terrains: list, maps: list, corridors: list, active: list, B: int):
        """(backend, slots (n,) int64 terrain index of each active robot in it, chunked) for
        this cycle's maps (module docstring, "Backends")."""
        if self.backend == "native":
            from emu_mjx import make_backend

            return make_backend("native", terrains, nthread=self.nthread), np.arange(len(active)), False
        from emu_mjx.sim_mjx import MjxBackend
        from search.oracle import ChunkedBackend

        ny, nx = map_grid_shape(self.map, max(float(c[1] - c[0]) for c in corridors))
        shape = (max([ny] + [m.blocks.shape[0] for m in maps]), max([nx] + [m.blocks.shape[1] for m in maps]))
        slots = np.asarray(active, np.int64)
        batch = _slot_batch(terrains, slots, B, shape)
        base = self._planners.get((B, *shape), lambda key: MjxBackend(batch, representation="blocks"))
        backend = base.with_terrains(batch)
        chunk = self.oracle.chunk
        return (backend if chunk is None else ChunkedBackend(backend, chunk)), slots, chunk is not None


def _require_block_windows(block_width: float) -> None:
    """ValueError unless MJX simulates ``block_width`` m map blocks as block windows (the
    representation whose grids `MjxBackend.with_terrains` can swap)."""
    from emu_mjx.colliders import choose_representation
    from emu_mjx.robot import RobotParams

    one = np.zeros((1, 1, 1), np.float32)
    if choose_representation(one, np.zeros((1, 2)), float(block_width), max(RobotParams().collider_radii)) != "blocks":
        raise ValueError(f"MapAStar(backend='mjx'): MapConfig.block_width {block_width!r} m is too fine for MJX "
                         f"block windows (the only grids it swaps per cycle); use coarser map blocks or 'native'")


@dataclasses.dataclass(frozen=True)
class MapAStarInstructor:
    """The A* on the robot's own map as a `search.instructors.Instructor` (registered as
    "map_astar"): a `MapAStar` controller drives one robot over the one terrain, on a
    simulator of its own, stepped by `search.oracle.control_episode` for at most
    ``max_steps``.

    Before step t the controller gets the frame sensed at the robot's rest state
    (`cloning.evaluate.cloned.make_sensor`, cast at ``sensor_cell`` m, its noise from
    ``numpy.random.default_rng([seed, terrain_id, t])`` as the console's frames), fuses it
    into its world model and plans on the map; its search keys are seeded by the episode's
    ``seed``. Stats: its searches, fallbacks and node expansions over the episode.

    Attributes:
      controller: the `MapAStar` (map rule, search ladder, planning backend); None: `MapAStar()`.
      max_steps: most steps (control cycles) of an episode.
      sensor_cell: m, the height-grid cell the range imager casts against.
      backend: the simulator the robot drives in, an `emu_mjx.make_backend` name.
    """

    controller: MapAStar | None = None
    max_steps: int = 60
    sensor_cell: float = SENSOR_CELL
    backend: str = "native"
    name = "map_astar"  # a class attribute: every episode it records says "map_astar"

    def demonstrate(self, spec, *, terrain_id: int = 0, seed: int = 0):
        """One episode (`search.traces.Episode`, instructor "map_astar") on the terrain of ``spec``."""
        import emu_mjx
        from cloning.evaluate.cloned import make_sensor
        from cloning.evaluate.controllers import Observation
        from search.oracle import control_episode

        terrain = emu_mjx.build_terrain(spec)
        sim = emu_mjx.make_backend(self.backend, [terrain])
        ctl = self.controller if self.controller is not None else MapAStar()
        ctl = dataclasses.replace(ctl, oracle=dataclasses.replace(ctl.oracle, seed=int(seed)))
        sense = make_sensor([terrain], self.sensor_cell, params=ctl.sensor_params,
                            rng=lambda _b, t: np.random.default_rng([int(seed), int(terrain_id), int(t)]))
        corridor = np.array([[terrain.corridor.y_min, terrain.corridor.y_max]])
        memo = {"state": ctl.reset(1)}

        def act(t, state, pose):
            frames = sense(np.zeros(1, np.int64), np.asarray(state.qpos), t, [0])
            a, memo["state"] = ctl.act(memo["state"], Observation(pose[None], corridor, frames, step=t))
            return a[0]

        def stats():
            return {k: int(getattr(memo["state"], k).sum()) for k in ("searches", "fallbacks", "expansions")}

        return control_episode(self.name, act, sim, terrain, terrain_id=terrain_id, seed=seed,
                               max_steps=self.max_steps, stats=stats)


register_instructor(MapAStarInstructor())
