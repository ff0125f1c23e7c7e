"""Demonstration traces -> labelled examples (features = attributes, instructor action = class).

Replay (:func:`replay_episode`): each step's rest state (trace ``qpos``: chassis centre and
orientation before the step) is sensed with the simulated sensors (range imager, attitude
unit, position tracker, with noise) on the episode's terrain; the frames are fused IN
ORDER along the episode by the world model, and both paper feature extractors (Block
Patterns, Planes and Deviations; `F.STEP_EXTRACTORS`), and any other registered extractor
``DatasetConfig.extractors`` names (the pipeline's ``extractors`` setting), are applied
after every frame. The class is the action the instructor took from that rest state.
Goal = the corridor (y_min, y_max) and desired heading 0 (world x).

Two sensor/feature paths (same definitions, see docs/design.md):

- ``backend="numpy"``: :func:`emu_mjx.sensors.sense_numpy` (exact caster) and the numpy
  world model; for small sets and the reference.
- ``backend="jax"``: :func:`emu_mjx.sensors.sense` and the same world model and
  extractors in one jitted program (`jax_replay_functions`), ``vmap``-ped over a batch of
  episodes (up to ``DatasetConfig.batch``, those of similar length together) and
  ``lax.scan``-ned over a chunk of ``DatasetConfig.chunk`` steps, the world model carried
  from chunk to chunk: one compile serves every group of one batch size and terrain
  shape. Shorter episodes and the padding of a batch to a power of two are NaN-pose
  frames, which the world model drops without touching its store; their rows are
  discarded. This is the dataset stage on a GPU (the pipeline's ``backend="mjx"``).

Noise seeds: the frame of step ``s`` of an episode is drawn from
``SeedSequence([config.seed, terrain_id, episode seed, s])`` (numpy) or
``fold_in(fold_in(fold_in(key(config.seed), terrain_id), episode seed), s)`` (JAX,
`frame_keys`), so an episode's features do not depend on the batch it is replayed in.
The two paths draw different noise (the same distribution) and the table records which
was used; given the same frames (`jax_replay_functions`'s ``frames``), the two give the
same features (tests/cloning/learn/test_dataset.py).

Dataset table (pyarrow, written as Parquet by :func:`write_dataset`), one row per example;
the provenance columns are `PROVENANCE_FIELDS` (name -> type, unit, meaning):

===============  =========  ===========================================================
column           type       meaning
===============  =========  ===========================================================
trace            string     source trace (file name or id given to the builder)
episode          int32      episode index in that trace file
terrain_id       int64      the episode's terrain number
step             int32      step within the episode
instructor       string     "autonomous" | "human"
footprint        float64    m, the search's sensing footprint at this step (NaN: human)
terrain_seed     int64      the terrain spec's seed
seed             int64      the instructor's seed
sensor_seed      int64      ``DatasetConfig.seed`` (noise entropy, see above)
action           int8       class: the instructor's action (0..7)
action_name      string     its name
flags            int32      world-model flags of the frame (bad range / pose, jump)
<feature name>   float32    every Block Patterns and Planes and Deviations feature by its
                            spec name (the 4 common features appear once), then those of
                            ``DatasetConfig.extractors`` not already held, NaN = unknown
===============  =========  ===========================================================

Column metadata (`with_column_metadata`): every field carries Arrow field metadata
``unit`` ("" = none: a label, index or count) and ``description``; a feature column's
come from its extractor's own `FeatureSpec` and add ``extractors`` (those whose vector
holds it). The schema key ``PANDAS_ATTRS`` holds the same as JSON ({"units": {column:
unit}, "descriptions": {column: description}}), which pandas (>= 2.1) restores as
``DataFrame.attrs`` in ``pd.read_parquet``. Files written before this carry neither;
`read_dataset` adds both from their stored specs.

Schema metadata: ``emu.dataset.format`` = "emu-dataset", ``emu.dataset.version`` = "1",
``emu.dataset.feature_specs`` (`dataset_extractors`' specs as JSON: names, units,
descriptions, version, settings), ``emu.dataset.config`` (sensor parameters, backend,
seed, chunk; the extra extractors where there are any),
``emu.dataset.sources`` (the trace episodes' metadata).

`write_dataset` writes the dataset card beside the file (`cloning.learn.dataset_card`).
"""

from __future__ import annotations

import dataclasses
import json
import os
from typing import Iterable, Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from cloning.core import features as F
from cloning.core import world_model as W
from cloning.learn.arff import write_arff
from emu_mjx.sensors import SENSOR_CELL

__all__ = ["DATASET_FORMAT", "DATASET_VERSION", "DatasetConfig", "ReplayFunctions", "replay_episode", "replay_episodes",
           "frame_rng", "frame_keys", "frame_base_keys", "jax_replay_functions", "terrain_arrays",
           "build_dataset", "replay_sharded", "write_dataset", "read_dataset", "filter_footprint", "examples", "export_arff",
           "feature_spec_of", "PROVENANCE", "PROVENANCE_FIELDS", "column_metadata", "with_column_metadata",
           "dataset_specs", "replay_frames", "feature_columns", "dataset_extractors", "replayed_extractors",
           "config_inputs", "with_actions"]

DATASET_FORMAT = "emu-dataset"
DATASET_VERSION = 1
EXTRACTORS = F.STEP_EXTRACTORS  # every dataset holds these columns (features.step's); DatasetConfig.extractors adds others
# name -> (Arrow type, unit ("" = none: a label, index or count), meaning) of the provenance columns
PROVENANCE_FIELDS: dict[str, tuple[pa.DataType, str, str]] = {
    "trace": (pa.string(), "", "source trace (file name or id given to the builder)"),
    "episode": (pa.int32(), "", "episode index in that trace file"),
    "terrain_id": (pa.int64(), "", "the episode's terrain number"),
    "step": (pa.int32(), "", "step (control cycle) within the episode, from 0"),
    "instructor": (pa.string(), "", "who demonstrated: 'autonomous' (A*) or 'human'"),
    "footprint": (pa.float64(), "m", "the search's sensing footprint at this step (NaN: a human step)"),
    "terrain_seed": (pa.int64(), "", "the terrain spec's seed"),
    "seed": (pa.int64(), "", "the instructor's seed (search or session seed)"),
    "sensor_seed": (pa.int64(), "", "DatasetConfig.seed: entropy of the replayed sensor noise"),
    "action": (pa.int8(), "", "class: the instructor's atomic action, 0..7 (emu_mjx.robot.ACTION_NAMES)"),
    "action_name": (pa.string(), "", "the name of that action"),
    "flags": (pa.int32(), "", "world-model flags of the frame (bits: bad range, bad pose, pose jump)"),
}
PROVENANCE = tuple(PROVENANCE_FIELDS)


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """How traces are replayed.

    seed: noise entropy. backend: "numpy" | "jax". sensor_cell: m, cell of the terrain
    height grid the imager casts against (must divide the block width). chunk: steps per
    JAX call; batch: most episodes per JAX call (a group is padded to a power of two;
    neither changes the features). sensors / features: sensor and feature parameters
    (paper defaults). extractors: registered extractors whose columns (and spec) the
    dataset holds besides `EXTRACTORS` (always held); kept in order, without repeats and
    without those of `EXTRACTORS`.
    """

    seed: int = 0
    backend: str = "numpy"
    sensor_cell: float = SENSOR_CELL
    chunk: int = 16
    batch: int = 256
    sensors: object = None  # emu_mjx.sensors.SensorParams; None = defaults
    features: F.FeatureParams = dataclasses.field(default_factory=F.FeatureParams)
    extractors: tuple[str, ...] = ()

    def __post_init__(self):
        if not isinstance(self.extractors, (tuple, list)) or not all(isinstance(e, str) for e in self.extractors):
            raise ValueError(f"DatasetConfig.extractors: expected a tuple of extractor names, got {self.extractors!r:.60}")
        for e in self.extractors:
            if e not in F.EXTRACTORS:
                raise ValueError(f"DatasetConfig.extractors: expected names of {', '.join(F.EXTRACTORS)}, got {e!r:.60}")
        object.__setattr__(self, "extractors", tuple(dict.fromkeys(e for e in self.extractors if e not in EXTRACTORS)))
        if self.backend not in ("numpy", "jax"):
            raise ValueError(f"DatasetConfig.backend: expected 'numpy' or 'jax', got {self.backend!r}")
        if int(self.chunk) < 1:
            raise ValueError(f"DatasetConfig.chunk: expected >= 1, got {self.chunk}")
        if int(self.batch) < 1:
            raise ValueError(f"DatasetConfig.batch: expected >= 1 episodes per JAX call, got {self.batch}")
        if self.sensors is None:
            from emu_mjx.sensors import SensorParams

            object.__setattr__(self, "sensors", SensorParams())
        if self.backend == "jax":
            from emu_mjx.terrain_specs import check_memory

            # what one full JAX call surely holds: its range and reflectance images (float32)
            frames = int(self.batch) * int(self.chunk) * self.sensors.width * self.sensors.height * 2 * 4
            check_memory("DatasetConfig.batch", frames, f"{int(self.batch)} episodes x {int(self.chunk)} steps of frames")

    def to_dict(self) -> dict:
        """The settings as JSON (a dataset's ``emu.dataset.config``); "extractors" only where
        there are any (a dataset of the paper's two reads as it did before them)."""
        d = {"seed": int(self.seed), "backend": self.backend, "sensor_cell": float(self.sensor_cell),
             "chunk": int(self.chunk), "batch": int(self.batch), "sensors": dataclasses.asdict(self.sensors)}
        return {**d, "extractors": list(self.extractors)} if self.extractors else d

    @classmethod
    def from_dict(cls, d: dict, features: F.FeatureParams | None = None) -> DatasetConfig:
        """The config `to_dict` gave (a dataset's ``emu.dataset.config``); features: its
        feature parameters, which that dict does not hold (None: the defaults)."""
        from emu_mjx.sensors import SensorParams

        tup = lambda v: tuple(tup(x) for x in v) if isinstance(v, list) else v  # noqa: E731 (JSON lists -> tuples)
        sensors = SensorParams(**{k: tup(v) for k, v in d["sensors"].items()}) if d.get("sensors") else None
        return cls(seed=int(d["seed"]), backend=d["backend"], sensor_cell=float(d["sensor_cell"]), chunk=int(d["chunk"]),
                   batch=int(d.get("batch", cls.batch)), sensors=sensors,
                   features=F.FeatureParams() if features is None else features,
                   extractors=tuple(d.get("extractors", ())))


def config_inputs(cfg: DatasetConfig) -> dict:
    """``dataclasses.asdict(cfg)`` without ``extractors`` where there are none: what a
    stage's reuse key holds of the replay (a run folder of the paper's two extractors made
    before `DatasetConfig.extractors` keeps its finished stages)."""
    d = dataclasses.asdict(cfg)
    if not d["extractors"]:
        del d["extractors"]
    return d


def dataset_extractors(cfg: DatasetConfig) -> tuple[str, ...]:
    """The extractors whose specs a dataset of `cfg` stores: `EXTRACTORS`, then ``cfg.extractors``."""
    return EXTRACTORS + cfg.extractors


def replayed_extractors(cfg: DatasetConfig) -> tuple[str, ...]:
    """Those of ``cfg.extractors`` whose vectors the replay computes besides `EXTRACTORS`':
    the ones with a column not already held (``paper_both``'s columns are the paper's two)."""
    held, out = set(feature_columns(cfg.features)), []
    for e in cfg.extractors:
        names = F.extractor(e).spec(cfg.features).names
        if not set(names) <= held:
            out.append(e)
            held.update(names)
    return tuple(out)


def feature_spec_of(extractor: str, params: F.FeatureParams = F.FeatureParams()) -> F.FeatureSpec:
    """The `FeatureSpec` of a registered extractor (`cloning.core.features.EXTRACTORS`)."""
    return F.extractor(extractor).spec(params)


def feature_columns(params: F.FeatureParams = F.FeatureParams(), extractors: Sequence[str] = ()) -> tuple[str, ...]:
    """The table's feature columns: BP names, then PD names not already present, then
    those of each of `extractors` (registered names) not already present."""
    cols = dict.fromkeys(F.block_patterns_spec(params).names)
    for e in ("planes_deviations", *extractors):
        cols.update(dict.fromkeys(n for n in F.extractor(e).spec(params).names if n not in cols))
    return tuple(cols)


def terrain_arrays(terrain_spec: str, cell: float):
    """(heights (my, mx) m, origin (2,) m, goal (3,)) of a terrain spec's height grid at
    `cell` m: what the imager casts against, and the corridor (y_min, y_max, heading 0)."""
    from emu_mjx import TerrainSpec, build_terrain

    t = build_terrain(TerrainSpec.from_json(terrain_spec))
    h, origin = t.height_grid(cell)
    goal = np.array([t.corridor.y_min, t.corridor.y_max, 0.0], np.float32)
    return h, np.asarray(origin, np.float64), goal


def _camera(cfg: DatasetConfig) -> W.Camera:
    from emu_mjx.sensors import camera_arrays

    return W.Camera(*camera_arrays(cfg.sensors))


def replay_episode(episode, cfg: DatasetConfig = DatasetConfig(), functions: ReplayFunctions | None = None):
    """Replay one :class:`search.traces.Episode` (or any object with ``terrain_spec``,
    ``terrain_id``, ``seed``, ``qpos`` (S, 11)): returns (bp (S, 484), pd (S, 100),
    flags (S,)) float32 / int32, rows in step order, then one (S, d) float32 per
    `replayed_extractors` of `cfg` (none by default). functions: the `ReplayFunctions`
    the JAX backend compiles into (None: new ones for this call)."""
    return replay_episodes([episode], cfg, functions)[0]


def replay_episodes(episodes: Sequence, cfg: DatasetConfig = DatasetConfig(), functions: ReplayFunctions | None = None,
                    bar=None) -> list:
    """`replay_episode` of every episode, in order. The numpy backend replays them one by
    one; the JAX backend replays up to ``cfg.batch`` episodes per program call (`vmap`
    over episodes, `lax.scan` over ``cfg.chunk`` steps, the world model carried from call
    to call), episodes of similar length together. bar: a tqdm bar advanced by the steps
    replayed (None: none)."""
    episodes = list(episodes)
    out: list = [None] * len(episodes)
    nb, npd = len(F.block_patterns_spec(cfg.features)), len(F.planes_deviations_spec(cfg.features))
    extra = [F.extractor(e).size(cfg.features) for e in replayed_extractors(cfg)]
    todo = []
    for i, e in enumerate(episodes):
        if np.asarray(e.qpos).size == 0:
            out[i] = (np.zeros((0, nb), np.float32), np.zeros((0, npd), np.float32), np.zeros(0, np.int32),
                      *[np.zeros((0, d), np.float32) for d in extra])
        else:
            todo.append(i)
    if cfg.backend == "numpy":
        for i in todo:
            out[i] = _replay_numpy(episodes[i], cfg)
            bar is None or bar.update(len(out[i][2]))
        return out
    functions = ReplayFunctions() if functions is None else functions
    todo.sort(key=lambda i: -np.asarray(episodes[i].qpos).reshape(-1, 11).shape[0])  # similar lengths together
    grids: dict = {}  # terrain spec -> its arrays, for this call
    for g0 in range(0, len(todo), int(cfg.batch)):
        group = todo[g0:g0 + int(cfg.batch)]
        for i, r in zip(group, _replay_jax_group([episodes[i] for i in group], cfg, functions, grids, bar)):
            out[i] = r
    return out


def frame_rng(seed: int, terrain_id: int, episode_seed: int, step: int) -> np.random.Generator:
    """The noise generator of step `step`'s frame in the numpy replay (module docstring);
    a controller driven with these frames (DAgger) sees exactly the replay's features."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(
        [int(seed), int(terrain_id) & 0xFFFFFFFF, int(episode_seed) & 0xFFFFFFFF, int(step)])))


def frame_keys(seed: int, terrain_id: int, episode_seed: int, steps: int):
    """(steps,) JAX keys of an episode's frames in the JAX replay (module docstring): step
    s senses with ``fold_in(base, s)``, base = `frame_base_keys`' key of the episode."""
    return _step_keys(frame_base_keys(seed, [terrain_id], [episode_seed]), int(steps))[0]


def _step_keys(bases: np.ndarray, steps: int):
    """(B, steps) JAX keys ``fold_in(base, s)`` of the base keys (B, 2) uint32."""
    import jax
    import jax.numpy as jnp

    one = lambda b: jax.vmap(lambda s: jax.random.fold_in(jax.random.wrap_key_data(b), s))(jnp.arange(steps))  # noqa: E731
    return jax.vmap(one)(jnp.asarray(bases))


def frame_base_keys(seed: int, terrain_ids, episode_seeds) -> np.ndarray:
    """(n, 2) uint32: the base key of each episode's frames in the JAX replay,
    ``fold_in(fold_in(key(seed), terrain_id), episode seed)``; a controller that senses
    cycle t with ``fold_in(base, t)`` (DAgger in the JAX episode loop) sees exactly the
    frames the replay fuses."""
    import jax
    import jax.numpy as jnp

    root = jax.random.key(int(seed))
    t = jnp.asarray(np.asarray(terrain_ids, np.int64).reshape(-1) & 0x7FFFFFFF, jnp.uint32)
    e = jnp.asarray(np.asarray(episode_seeds, np.int64).reshape(-1) & 0x7FFFFFFF, jnp.uint32)
    fold = jax.vmap(lambda a, b: jax.random.key_data(jax.random.fold_in(jax.random.fold_in(root, a), b)))
    return np.asarray(fold(t, e), np.uint32)


def replay_frames(episode, cfg: DatasetConfig = DatasetConfig()):
    """The numpy replay of one episode, step by step: yields (frame (an
    `emu_mjx.sensors.Frame`), grid (the world model's `RobotGrid` after fusing it), bp
    (484,), pd (100,) float32, flags int) per step, the frames sensed and fused exactly as
    the dataset's numpy backend does (`frame_rng` noise): what `emu view` shows."""
    for fr, grid, (bp, pd), flags in _replay_vectors(episode, cfg, EXTRACTORS):
        yield fr, grid, bp, pd, flags


def _replay_vectors(episode, cfg: DatasetConfig, names: tuple[str, ...]):
    """The numpy replay of one episode: yields (frame, grid, the vectors of the extractors
    `names` (`F.step_vectors`), flags int) per step."""
    from emu_mjx.sensors import sense_numpy

    h, origin, goal, p, R = _poses_on(terrain_arrays(episode.terrain_spec, cfg.sensor_cell), episode)
    cam = _camera(cfg)
    st = W.init_state(cfg.features.world, np)
    for s in range(len(p)):
        g = frame_rng(cfg.seed, int(episode.terrain_id), int(episode.seed), s)
        fr = sense_numpy(g, h, cfg.sensor_cell, origin, p[s], R[s], goal, cfg.sensors)
        st, grid, vectors = F.step_vectors(st, fr, cam, names, cfg.features, np)
        yield fr, grid, vectors, int(st.flags)


def _replay_numpy(episode, cfg: DatasetConfig):
    """(bp, pd, flags, *the `replayed_extractors`' vectors) of one episode (`replay_episode`)."""
    rows = [(vectors, fl) for _, _, vectors, fl in _replay_vectors(episode, cfg, EXTRACTORS + replayed_extractors(cfg))]
    bp, pd, *extra = (np.stack([v[k] for v, _ in rows]) for k in range(len(rows[0][0])))
    return (bp, pd, np.asarray([fl for _, fl in rows], np.int32), *extra)


class ReplayFunctions:
    """The jitted functions of the JAX replay for each (sensors, features, chunk) of a
    `DatasetConfig` (compared by value), the `max_size` most recently used: ``frames``
    senses the frames of a chunk of steps of a batch of episodes, ``scan`` senses them
    and scans the world model and extractors over them (`jax_replay_functions`).
    `build_dataset` makes one per call; share one between `replay_episodes` calls to
    compile once. `compilations` counts the pairs built.
    """

    def __init__(self, max_size: int = 4):
        from emu_mjx.compiled import CompiledCache

        self._fns = CompiledCache(max_size)

    @property
    def compilations(self) -> int:
        return self._fns.compilations

    def __len__(self) -> int:
        return len(self._fns)

    def get(self, cfg: DatasetConfig):
        """(frames, scan) of `cfg`'s settings, built on first use."""
        extra = replayed_extractors(cfg)
        key = (cfg.sensors, cfg.features, int(cfg.chunk)) + ((extra,) if extra else ())
        return self._fns.get(key, lambda _: jax_replay_functions(_camera(cfg), cfg.sensors, cfg.features, extra))


def jax_replay_functions(cam: W.Camera, sensors, features: F.FeatureParams, extractors: tuple[str, ...] = ()):
    """The JAX replay's two jitted programs, batched over B episodes and C steps:

    ``frames(keys (B, C), h (B, my, mx), cell, origin (B, 2), p (B, C, 3), R (B, C, 3, 3),
    goal (B, 3), valid (B, C)) -> Frame`` with (B, C) leading axes: the frames the replay
    fuses (pose NaN where not `valid`, which the world model drops);
    ``scan(state (B, ...), <the same arguments>) -> (state, ((bp (B, C, 484), pd (B, C, 100),
    *one (B, C, d) per extractor of `extractors`), flags (B, C)))``: those frames sensed one
    step at a time and fused in order (`F.step_vectors` of `EXTRACTORS` + `extractors`)."""
    import jax
    import jax.numpy as jnp

    from emu_mjx.sensors import sense

    def frame(key, h, cell, origin, p, R, goal, valid):
        fr = sense(key, h, cell, origin, p, R, goal, sensors)
        return fr._replace(pose=jnp.where(valid, fr.pose, jnp.nan))

    per_step = (0, None, None, None, 0, 0, None, 0)
    per_episode = (0, 0, None, 0, 0, 0, 0, 0)
    frames = jax.jit(jax.vmap(jax.vmap(frame, in_axes=per_step), in_axes=per_episode))

    def episode(st, keys, h, cell, origin, p, R, goal, valid):
        def body(st, x):
            fr = frame(x[0], h, cell, origin, x[1], x[2], goal, x[3])
            st, _, vectors = F.step_vectors(st, fr, cam, EXTRACTORS + tuple(extractors), features, jnp)
            return st, (vectors, st.flags)

        return jax.lax.scan(body, st, (keys, p, R, valid))

    return frames, jax.jit(jax.vmap(episode, in_axes=(0, *per_episode)))


def _group_arrays(episodes: Sequence, cfg: DatasetConfig, grids: dict):
    """The JAX replay's inputs for a group of episodes padded to B = a power of two
    (`emu_mjx.sim.padded_batch`) and n steps (a multiple of ``cfg.chunk``): keys (B, n),
    h (B, my, mx) (zero beyond a smaller terrain: the imager's height outside a grid),
    origin (B, 2), goal (B, 3), p (B, n, 3), R (B, n, 3, 3), valid (B, n) bool, steps (b,)."""
    import jax.numpy as jnp

    from emu_mjx.sim import padded_batch

    arrays = []
    for e in episodes:
        if e.terrain_spec not in grids:
            grids[e.terrain_spec] = terrain_arrays(e.terrain_spec, cfg.sensor_cell)
        arrays.append(_poses_on(grids[e.terrain_spec], e))
    steps = np.array([len(a[3]) for a in arrays])
    B, C = padded_batch(len(episodes), 1), int(cfg.chunk)
    n = -(-int(steps.max()) // C) * C
    shape = tuple(np.max([a[0].shape for a in arrays], axis=0))
    h = np.zeros((B, *shape), np.float32)
    origin, goal = np.zeros((B, 2), np.float32), np.zeros((B, 3), np.float32)
    p, R = np.zeros((B, n, 3), np.float32), np.tile(np.eye(3, dtype=np.float32), (B, n, 1, 1))
    valid = np.zeros((B, n), bool)
    bases = frame_base_keys(cfg.seed, [e.terrain_id for e in episodes], [e.seed for e in episodes])
    bases = np.concatenate([bases, np.repeat(bases[:1], B - len(episodes), 0)])
    keys = _step_keys(bases, n)
    for b, (hh, o, g, pp, RR) in enumerate(arrays):
        h[b, :hh.shape[0], :hh.shape[1]], origin[b], goal[b] = hh, o, g
        p[b, :len(pp)], R[b, :len(pp)], valid[b, :len(pp)] = pp, RR, True
    return keys, jnp.asarray(h), jnp.asarray(origin), jnp.asarray(goal), p, R, valid, steps


def _poses_on(grid, episode):
    """(heights, origin, goal, p (S, 3), R (S, 3, 3)) of `episode` on its terrain `grid`."""
    from emu_mjx.scene import quat_to_matrix

    qpos = np.asarray(episode.qpos, np.float64).reshape(-1, 11)
    return (*grid, qpos[:, :3], quat_to_matrix(np.asarray(qpos[:, 3:7], np.float64), np))


def _replay_jax_group(episodes: Sequence, cfg: DatasetConfig, functions: ReplayFunctions, grids: dict, bar) -> list:
    """The JAX replay of a group of episodes in one batch (`_group_arrays`), ``cfg.chunk``
    steps per call; [(bp, pd, flags, *extra vectors)] in the group's order."""
    import jax.numpy as jnp

    _, scan = functions.get(cfg)
    keys, h, origin, goal, p, R, valid, steps = _group_arrays(episodes, cfg, grids)
    st = F.batch_state(cfg.features, len(h))
    cell, C, out = jnp.float32(cfg.sensor_cell), int(cfg.chunk), []
    for c0 in range(0, valid.shape[1], C):
        sl = slice(c0, c0 + C)
        st, (vectors, fl) = scan(st, keys[:, sl], h, cell, origin, jnp.asarray(p[:, sl]), jnp.asarray(R[:, sl]), goal,
                                 jnp.asarray(valid[:, sl]))
        out.append((np.asarray(vectors[0]), np.asarray(vectors[1]), np.asarray(fl), *map(np.asarray, vectors[2:])))
        bar is None or bar.update(int(valid[:, sl].sum()))
    arrays = [np.concatenate([o[i] for o in out], axis=1) for i in range(len(out[0]))]
    return [tuple(a[b, :s].astype(np.int32 if i == 2 else np.float32) for i, a in enumerate(arrays))
            for b, s in enumerate(steps)]


def _episodes_of(source):
    """(name, [Episode]) from a trace path, a TraceFile, or a list of Episodes."""
    from search.traces import TraceFile, read_traces, table_to_episodes

    if isinstance(source, (str, os.PathLike)):
        return os.path.basename(os.fspath(source)), table_to_episodes(read_traces(source))
    if isinstance(source, TraceFile):
        return "tracefile", table_to_episodes(source)
    return "episodes", list(source)


def _replay_in_order(episodes: Sequence, cfg: DatasetConfig, functions: ReplayFunctions | None, progress: bool):
    """`replay_episodes` of all `episodes` (an iterator in their order), with a tqdm bar over steps."""
    from tqdm import tqdm

    with tqdm(total=sum(e.steps for e in episodes), desc="dataset", unit="step", disable=not progress) as bar:
        return iter(replay_episodes(episodes, cfg, functions, bar))


class _ReplayTask:
    """The worker side of `replay_sharded` (`search.distributed` builds it in each worker):
    episodes: every episode; ranges: part -> [a, b) of them. backend_kw is the engine's
    (threads for a simulator) and unused: the replay simulates nothing."""

    def __init__(self, episodes: Sequence, cfg: DatasetConfig, ranges: list, backend_kw: dict):
        self.episodes, self.cfg, self.ranges = episodes, cfg, ranges
        self.functions = ReplayFunctions() if cfg.backend == "jax" else None

    def run(self, parts: list[int]):
        """Yields ("part", p, `replay_episodes` of part p's episodes, counters), then ("end", {})."""
        import time

        for p in parts:
            a, b = self.ranges[p]
            t0 = time.perf_counter()
            out = replay_episodes(self.episodes[a:b], self.cfg, self.functions)
            yield "part", p, out, {"steps": sum(self.episodes[i].steps for i in range(a, b)),
                                   "busy_s": time.perf_counter() - t0}
        yield "end", {}


def replay_sharded(episodes: Sequence, cfg: DatasetConfig = DatasetConfig(), *, scale, parts: int | None = None,
                   progress: bool = False) -> list:
    """`replay_episode` of every episode, on the workers `scale` names (a
    `search.distributed.Scale`: local processes or Ray), in the episodes' order: the same
    arrays as replaying them here (an episode's frames, noise and world model depend on
    it alone). parts: contiguous parts the episodes are cut into (None: two per worker).
    Raises `search.distributed.WorkerFailed` when a part or a worker keeps failing."""
    from search.distributed import compute_parts, split_ranges

    episodes = list(episodes)
    if not episodes:
        return []
    ranges = split_ranges(len(episodes), scale, parts)

    def kwargs(backend_kw: dict) -> dict:
        return {"episodes": episodes, "cfg": cfg, "ranges": ranges, "backend_kw": backend_kw}

    sizes = {p: sum(episodes[i].steps for i in range(a, b)) for p, (a, b) in enumerate(ranges)}
    out = compute_parts(f"{__name__}:_ReplayTask", kwargs, sizes, scale, mjx=cfg.backend == "jax", what="dataset",
                        unit="step", progress=progress)
    return [r for p in range(len(ranges)) for r in out[p]]


def build_dataset(sources: Iterable, cfg: DatasetConfig = DatasetConfig(), names: Sequence[str] | None = None,
                  functions: ReplayFunctions | None = None, keep: Sequence | None = None, *,
                  progress: bool = False, scale=None) -> pa.Table:
    """Labelled examples from trace files / TraceFiles / lists of Episodes (see module doc).
    functions: the `ReplayFunctions` of the JAX backend (None: new ones for this call).
    keep: per source, per episode, an (S,) bool mask of the steps that become rows (None:
    all). Every step's frame is fused by the world model in order either way, so a kept
    row's features are those the robot had there: DAgger's unlabelled states (the
    instructor found no path) are driven through but give no example.
    progress: a tqdm bar over the demonstration steps replayed (every source is read
    first, for the total).
    scale: a `search.distributed.Scale`: the episodes are replayed on its workers
    (`replay_sharded`); the table is the same, row for row and byte for byte, since an
    episode's replay depends only on the episode and `cfg`."""
    from emu_mjx.robot import ACTION_NAMES

    cols_f = feature_columns(cfg.features, cfg.extractors)
    pick = _column_picks(cfg)
    prov = {k: [] for k in PROVENANCE}
    feats, source_meta = [], []
    loaded = [_episodes_of(src) for src in sources]
    flat = [e for _, eps in loaded for e in eps]
    if scale is not None:
        replayed = iter(replay_sharded(flat, cfg, scale=scale, progress=progress))
    else:
        replayed = _replay_in_order(flat, cfg, functions, progress)
    for si, (name, eps) in enumerate(loaded):
        if names is not None:
            name = names[si]
        for ei, e in enumerate(eps):
            bp, pd, fl, *extra = next(replayed)
            S_ = e.steps
            source_meta.append({"trace": name, "episode": ei, **e.meta()})
            if S_ == 0:
                continue
            rows = np.ones(S_, bool) if keep is None else np.asarray(keep[si][ei], bool)
            if rows.shape != (S_,):
                raise ValueError(f"keep[{si}][{ei}]: expected an ({S_},) bool mask, got shape {rows.shape}")
            feats.append(np.concatenate([v[:, k] for v, k in zip([bp, pd, *extra], pick)], axis=1)[rows])
            act = np.asarray(e.action, np.int64)[rows]
            step = np.arange(S_, dtype=np.int32)[rows]
            fl = fl[rows]
            S_ = int(rows.sum())
            prov["trace"] += [name] * S_
            prov["episode"].append(np.full(S_, ei, np.int32))
            prov["terrain_id"].append(np.full(S_, e.terrain_id, np.int64))
            prov["step"].append(step)
            prov["instructor"] += [e.instructor] * S_
            prov["footprint"].append(np.asarray(e.footprint, np.float64)[rows])
            prov["terrain_seed"].append(np.full(S_, e.terrain_seed, np.int64))
            prov["seed"].append(np.full(S_, e.seed, np.int64))
            prov["sensor_seed"].append(np.full(S_, cfg.seed, np.int64))
            prov["action"].append(act.astype(np.int8))
            prov["action_name"] += [ACTION_NAMES[int(a)] for a in act]
            prov["flags"].append(fl)
    types = {k: v[0] for k, v in PROVENANCE_FIELDS.items()}
    arrays, fields = [], []
    for k in PROVENANCE:
        v = prov[k]
        if types[k] != pa.string():
            v = np.concatenate(v) if v else np.zeros(0)
        arrays.append(pa.array(v, type=types[k]))
        fields.append(pa.field(k, types[k]))
    Xf = np.concatenate(feats) if feats else np.zeros((0, len(cols_f)), np.float32)
    for j, n in enumerate(cols_f):
        arrays.append(pa.array(Xf[:, j].astype(np.float32), type=pa.float32(), from_pandas=False))
        fields.append(pa.field(n, pa.float32()))
    meta = {"emu.dataset.format": DATASET_FORMAT, "emu.dataset.version": str(DATASET_VERSION),
            "emu.dataset.feature_specs": json.dumps({e: feature_spec_of(e, cfg.features).to_dict()
                                                     for e in dataset_extractors(cfg)}),
            "emu.dataset.config": json.dumps(cfg.to_dict()),
            "emu.dataset.sources": json.dumps(source_meta)}
    return with_column_metadata(pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=meta)))


def _column_picks(cfg: DatasetConfig) -> list:
    """Per replayed vector (bp, pd, then `replayed_extractors`'), the indices of its
    entries that are new columns, in `feature_columns` order (bp: a full slice)."""
    held, picks = set(F.block_patterns_spec(cfg.features).names), [slice(None)]
    for e in ("planes_deviations", *replayed_extractors(cfg)):
        names = F.extractor(e).spec(cfg.features).names
        picks.append([i for i, n in enumerate(names) if n not in held])
        held.update(names)
    return picks


def column_metadata(specs: dict) -> dict[str, dict[str, str]]:
    """column -> {"unit", "description"} of every column of a dataset whose stored feature
    specs are `specs` ({extractor: `FeatureSpec.to_dict()`}): the provenance columns'
    from `PROVENANCE_FIELDS`, a feature column's from the spec of the first extractor
    holding it, plus "extractors": every extractor holding it, comma-separated."""
    out = {k: {"unit": u, "description": d} for k, (_, u, d) in PROVENANCE_FIELDS.items()}
    for ex, spec in specs.items():
        for f in spec["features"]:
            m = out.setdefault(f["name"], {"unit": f.get("unit") or "", "description": f.get("description") or ""})
            m["extractors"] = ",".join(filter(None, (m.get("extractors"), ex)))
    return out


def with_column_metadata(table: pa.Table) -> pa.Table:
    """The dataset table with every column's `column_metadata` (from its own stored
    feature specs) as Arrow field metadata (b"unit", b"description", b"extractors"), so
    ``pyarrow.parquet.read_schema(path).field(name).metadata`` gives them, and the same
    as the schema key b"PANDAS_ATTRS" ({"units": {column: unit}, "descriptions":
    {column: description}}), which ``pandas.read_parquet`` (pandas >= 2.1) restores as
    ``DataFrame.attrs``. The columns' data are untouched."""
    cols = column_metadata(dataset_specs(table))
    fields = [f.with_metadata(cols[f.name]) if f.name in cols else f for f in table.schema]
    attrs = {"emu.dataset.format": DATASET_FORMAT,
             "units": {n: cols[n]["unit"] for n in table.schema.names if n in cols},
             "descriptions": {n: cols[n]["description"] for n in table.schema.names if n in cols}}
    meta = {**(table.schema.metadata or {}), b"PANDAS_ATTRS": json.dumps(attrs).encode()}
    return pa.Table.from_arrays(table.columns, schema=pa.schema(fields, metadata=meta))


def write_dataset(path, table: pa.Table) -> str:
    """Write the dataset table (with its `with_column_metadata`) as Parquet atomically
    (`emu_mjx.files.atomic_target`), then its dataset card beside it (`cloning.learn.dataset_card.write_dataset_card`:
    ``<stem>.info.json`` and ``<stem>.README.md``)."""
    from cloning.learn.dataset_card import write_dataset_card
    from emu_mjx.files import atomic_target

    table = with_column_metadata(table)
    with atomic_target(path) as tmp:
        pq.write_table(table, tmp)
    write_dataset_card(path, table)
    return os.fspath(path)


def read_dataset(path) -> pa.Table:
    """Read and validate a dataset file (format, version, provenance and feature columns);
    the table carries its `with_column_metadata` whether the file has it or not."""
    from emu_mjx.files import FileError, read_versioned_table

    path = os.fspath(path)
    t, meta = read_versioned_table(path, "emu.dataset", DATASET_FORMAT, DATASET_VERSION, "read_dataset")
    try:
        specs = json.loads(meta["emu.dataset.feature_specs"])
        need = list(PROVENANCE) + [f["name"] for s in specs.values() for f in s["features"]]
    except (KeyError, TypeError, AttributeError, ValueError) as e:  # no, or damaged, feature specs in the metadata
        raise FileError(path, f"read_dataset: its feature specs (schema metadata) do not read ({type(e).__name__}: "
                              f"{str(e)[:80]})") from None
    missing = [c for c in need if c not in t.schema.names]
    if missing:
        raise FileError(path, f"read_dataset: missing columns {missing[:5]}{'...' if len(missing) > 5 else ''}")
    return with_column_metadata(t)  # a file written before the field metadata gets it too


def dataset_specs(table: pa.Table) -> dict:
    """The feature specs stored with a dataset: {extractor: spec dict}."""
    return json.loads(table.schema.metadata[b"emu.dataset.feature_specs"].decode())


def filter_footprint(table: pa.Table, lo: float = 0.5, hi: float = 1.0, keep_unknown: bool = False) -> pa.Table:
    """Rows whose sensing footprint is in [lo, hi] m (the paper's 0.5-1 m filter, applied at
    training time). Rows with unknown footprint (NaN: human steps) are kept only with
    ``keep_unknown``."""
    fp = table.column("footprint")
    ok = pc.and_(pc.greater_equal(fp, lo), pc.less_equal(fp, hi))
    ok = pc.fill_null(ok, False)
    if keep_unknown:
        ok = pc.or_(ok, pc.is_nan(fp))
    return table.filter(ok)


def with_actions(table: pa.Table, actions) -> pa.Table:
    """`table` with its class replaced: "action" by ``actions`` (n,) int in 0..7 and
    "action_name" by their names (the other columns, and every metadata, as they were)."""
    from emu_mjx.robot import ACTION_NAMES

    a = np.asarray(actions).astype(np.int64)
    if a.shape != (table.num_rows,) or (len(a) and (a.min() < 0 or a.max() >= len(ACTION_NAMES))):
        raise ValueError(f"actions: expected ({table.num_rows},) action ids in 0..{len(ACTION_NAMES) - 1}")
    for name, values in (("action", a), ("action_name", [ACTION_NAMES[int(x)] for x in a])):
        i = table.schema.get_field_index(name)
        table = table.set_column(i, table.schema.field(i), pa.array(values, table.schema.field(i).type))
    return table


def examples(table: pa.Table, extractor: str = "planes_deviations"):
    """(X (n, d) float32 in the stored spec's order, y (n,) int64, spec dict). ValueError,
    naming the extractors it holds, for an extractor the dataset was not replayed with."""
    specs = dataset_specs(table)
    if extractor not in specs:
        raise ValueError(f"extractor: this dataset holds the columns of {', '.join(specs)}, not {extractor!r:.60} "
                         "(replay its demonstrations with it: emu pipeline --extractors, DatasetConfig.extractors)")
    spec = specs[extractor]
    names = [f["name"] for f in spec["features"]]
    if table.num_rows == 0:
        return np.zeros((0, len(names)), np.float32), np.zeros(0, np.int64), spec
    X = np.stack([table.column(n).to_numpy(zero_copy_only=False) for n in names], axis=1).astype(np.float32)
    y = table.column("action").to_numpy().astype(np.int64)
    return X, y, spec


def export_arff(path, table: pa.Table, extractor: str = "planes_deviations", relation: str | None = None,
                comments=()) -> str:
    """Write the examples of one extractor as ARFF (Weka), class = action name; the header
    comments list each feature's unit, then ``comments``."""
    from emu_mjx.robot import ACTION_NAMES

    X, y, spec = examples(table, extractor)
    units = [f"{f['name']}: {f.get('unit') or '-'}" for f in spec["features"]]
    write_arff(path, X, y, class_names=ACTION_NAMES, feature_names=[f["name"] for f in spec["features"]],
               relation=relation or f"emu-{extractor}-{spec['version']}", class_attribute="action",
               comments=[*comments, "units of the features:", *units])
    return os.fspath(path)
