"""DAgger with the A* instructor (Ross et al. 2011; with trees, VIPER, Bastani et al. 2018).

Iteration 0 is the plain clone (the pipeline's tree, trained on the instructor's
demonstrations). Iteration i = 1..N (the loop is `cloning.learn.imitation.dagger_loop`, the
one `cloning.learn.imitation.dagger` runs for any expert, learner and world; steps 1-3 are
its ``collect``, step 4 its ``fit``):

1. the controller of iteration i-1, the exported package exactly as it ships (Robot
   Stuck rule on), drives one episode on each of ``DaggerConfig.terrains`` fresh terrains
   of the training seed family (ids after the demonstrations' and the earlier
   iterations'; disjoint from the selection and evaluation terrains, `check_disjoint`);
2. every rest state it visits (each control cycle before its episode ended) is labelled
   by the instructor (`search.labels.label_states`: the demonstrations' weighted A*, from
   that exact state, 1 m goal line, frozen stochasticity inside the search). A state whose
   search finds no path is counted ("budget", "exhausted") and gives no example. With
   probability ``beta[i-1]`` (0 past the schedule) a cycle executes the instructor's
   action instead of the clone's (its labels are then made during the episode, with the
   same keys as afterwards, so they are the same labels);
   With ``DaggerConfig.labeller`` "map_astar" the labeller is instead the A* on the robot's
   own map, fed the frames the clone saw (`cloning.app.map_labels`; the episodes then run
   through the harness on either backend, and the mixture executes its actions); with
   "policy" a teacher policy, no search at all (`cloning.app.policy_labels`: VIPER-style
   distillation; each state's label is the teacher's argmax on its own extractor's
   features there, made from the replay of step 3);
3. the frames of each episode are replayed through the dataset path with the noise the
   controller saw (`cloning.learn.dataset.frame_rng`), so every example holds the features
   the controller computed at that state, and the labelled ones become rows;
4. J48 is trained on the demonstrations' training rows plus every iteration's rows so far
   (optionally weighted, VIPER-style, by how much the choice matters: the label's
   cost-to-go gap, normalised to mean 1 over the DAgger rows; demonstration rows weigh 1),
   and exported as the controller of iteration i (with ``DaggerConfig.max_leaves``, a tree of
   at most that many leaves: `cloning.learn.tree_size`).

The sensing-footprint filter: a label is the first decision of a 1 m search, whose
footprint (how far ahead the search ranged) is the goal line's distance or a little more
(1.03-1.2 m for 90 % of the demonstrations' first steps), so the paper's 0.5-1 m window
would drop nearly every label; DAgger rows are kept whatever their footprint by default
(`DaggerConfig.label_footprint` applies a window), and every label's footprint is stored.

Resumable: each finished iteration (its visited states, labels and rows) is a stage of
the run folder (`dagger/<extractor>/iter-<i>.*`, fingerprinted on everything it depends
on, the previous iteration's model file included); killed during an iteration and started
again, a run keeps the finished ones and redoes the rest, ending with the same datasets
and trees.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from cloning.app import runlog
from cloning.app.demonstrations import instruct, replay_dataset
from cloning.app.evaluation import evaluate_controllers
from cloning.app.run import Run
from cloning.app.training import Fit, TrainingSet, export_clone, fit_table
from cloning.core import features as F
from cloning.learn.dataset import config_inputs
from cloning.learn.imitation import beta_at, beta_draws, dagger_loop

__all__ = ["DaggerConfig", "DaggerIteration", "LABELLERS", "aggregate_iterations", "collect_iteration", "dagger_specs",
           "drive_clone_jax", "iteration_inputs", "label_search_config", "load_iteration", "more_data", "run_dagger",
           "save_iteration", "select_iteration", "teacher_of", "visited_states"]

WEIGHTINGS = ("none", "viper")
# `DaggerConfig.to_dict` writes them only where not at their default
LATER_SETTINGS = ("label_searches", "labeller", "teacher", "max_leaves")
# who labels the visited states (`cloning.app.map_labels` for "map_astar", `cloning.app.policy_labels` for "policy")
LABELLERS = ("instructor", "map_astar", "policy")


@dataclasses.dataclass(frozen=True)
class DaggerConfig:
    """Static settings of the DAgger iterations.

    Attributes:
      iterations: N, DAgger iterations after the plain clone (0: none).
      terrains: fresh training-family terrains the clone drives per iteration.
      beta: P(a cycle executes the instructor's action) at iterations 1, 2, ...; 0 after.
      weighting: "none" or "viper" (examples weighted by the label's cost-to-go gap).
      label_footprint: sensing-footprint window (m) for DAgger rows, or None (keep all).
      seed: seed of the label searches, the beta draws and the iterations' episodes.
      pool: label searches in flight at once (None: 16 native; on MJX 1024 with the beta mixture, else
        every visited state of the iteration in one batch).
      label_searches: R, searches per visited state under independent keys, their majority the
        label and ties no label (`search.labels.majority_labels`); 1: one search, as before.
      labeller: who labels the visited states, one of `LABELLERS`: "instructor" (the ground-truth
        A* in the simulator from each exact state) or "map_astar" (the A* on the robot's own map,
        fed the frames the clone saw: `cloning.app.map_labels`) or "policy" (the teacher policy
        of ``teacher``, no search: `cloning.app.policy_labels`). Written to JSON only where it is
        not "instructor" (a default run's files and fingerprints read as before it).
      teacher: the labeller "policy"'s teacher file (`cloning.learn.teacher`), else None.
      max_leaves: the DAgger trees' leaf budget (`cloning.learn.tree_size`), or None (the plain J48 fit).
        Iteration 0 (the pipeline's plain clone) is not bounded.
    The last two, like ``label_searches`` and ``labeller``, are written only where set (`LATER_SETTINGS`).
    """

    iterations: int = 0
    terrains: int = 6
    beta: tuple[float, ...] = (0.5,)
    weighting: str = "none"
    label_footprint: tuple[float, float] | None = None
    seed: int = 44
    pool: int | None = None
    label_searches: int = 1
    labeller: str = "instructor"
    teacher: str | None = None
    max_leaves: int | None = None

    def __post_init__(self):
        if not (isinstance(self.iterations, int) and self.iterations >= 0):
            raise ValueError(f"DaggerConfig.iterations: expected an integer >= 0, got {self.iterations!r}")
        if not (isinstance(self.terrains, int) and self.terrains >= 1):
            raise ValueError(f"DaggerConfig.terrains: expected an integer >= 1, got {self.terrains!r}")
        beta = tuple(float(b) for b in self.beta)
        if any(not (0.0 <= b <= 1.0) for b in beta):
            raise ValueError(f"DaggerConfig.beta: expected probabilities in [0, 1], got {self.beta!r}")
        object.__setattr__(self, "beta", beta)
        if self.weighting not in WEIGHTINGS:
            raise ValueError(f"DaggerConfig.weighting: expected one of {WEIGHTINGS}, got {self.weighting!r}")
        if self.pool is not None and not (isinstance(self.pool, int) and self.pool >= 1):
            raise ValueError(f"DaggerConfig.pool: expected None or an integer >= 1, got {self.pool!r}")
        R = self.label_searches
        if isinstance(R, bool) or not (isinstance(R, int) and R >= 1):
            raise ValueError(f"DaggerConfig.label_searches: expected an integer >= 1, got {self.label_searches!r}")
        if self.labeller not in LABELLERS:
            raise ValueError(f"DaggerConfig.labeller: expected one of {LABELLERS}, got {self.labeller!r}")
        self._check_teacher()
        M = self.max_leaves
        if M is not None and (isinstance(M, bool) or not (isinstance(M, int) and M >= 1)):
            raise ValueError(f"DaggerConfig.max_leaves: expected None or an integer >= 1, got {M!r}")

    def _check_teacher(self) -> None:
        """The labeller "policy" needs a teacher file, and only it takes one; no search settings."""
        if self.teacher is not None and not (isinstance(self.teacher, str) and self.teacher):
            raise ValueError(f"DaggerConfig.teacher: expected None or a teacher file's path, got {self.teacher!r:.60}")
        if self.labeller == "policy":
            if self.teacher is None:
                raise ValueError("DaggerConfig.teacher: the labeller 'policy' needs a teacher file (--dagger-teacher PATH)")
            if self.label_searches != 1 or self.label_footprint is not None:
                raise ValueError("DaggerConfig.label_searches / label_footprint: the labeller 'policy' runs no search "
                                 "(one label per state, no footprint): leave them at 1 and None")
        elif self.teacher is not None:
            raise ValueError(f"DaggerConfig.teacher: only the labeller 'policy' takes a teacher "
                             f"(--dagger-labeller policy), got the labeller {self.labeller!r}")

    def beta_at(self, i: int) -> float:
        """beta of iteration i (1-based); 0 past the schedule (`cloning.learn.imitation.beta_at`)."""
        return beta_at(self.beta, i)

    def to_dict(self) -> dict:
        """The settings; those added after runs were made (`LATER_SETTINGS`) only where not at
        their default, so those runs' config.json and tree provenance stay as they were."""
        return {k: v for k, v in dataclasses.asdict(self).items()
                if not (k in LATER_SETTINGS and v == DaggerConfig.__dataclass_fields__[k].default)}


@dataclasses.dataclass(frozen=True)
class DaggerIteration:
    """What one iteration collected.

    Attributes:
      terrain_id: (V,) int64 training-family id of each visited state's terrain.
      cycle: (V,) int32 the control cycle of each visited state.
      qpos (V, 11), qvel (V, 10), pose (V, 3): the visited rest states.
      executed: (V,) int32 the action executed there (the clone's, or the instructor's
        with probability beta).
      labels: `search.labels.Labels` of the V states.
      outcome: (E,) str how each of the iteration's E episodes ended.
      table: the dataset rows of the labelled states (`cloning.learn.dataset` table).
    """

    terrain_id: np.ndarray
    cycle: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    pose: np.ndarray
    executed: np.ndarray
    labels: object
    outcome: np.ndarray
    table: object

    def summary(self) -> dict:
        out = {k: int(np.sum(self.outcome == k)) for k in sorted(set(self.outcome.tolist()))}
        return {**self.labels.counts(), "rows": int(self.table.num_rows), "episodes": int(len(self.outcome)),
                "episode_outcomes": out}


def dagger_specs(n_train: int, train_seed: int, dc: DaggerConfig) -> tuple:
    """The DAgger terrains of all iterations: training-family ids n_train .. n_train + N*M - 1."""
    from search.batch import terrain_specs

    return tuple(terrain_specs(n_train + dc.iterations * dc.terrains, train_seed)[n_train:])


@dataclasses.dataclass(frozen=True, eq=False)
class _Mixed:
    """The clone driving, the instructor's action executed with probability beta. Its
    labels are made during the episode (the same keys as afterwards: the same labels) and
    kept in ``record``: (robot, cycle) -> one-state `Labels`."""

    clone: object  # cloning.evaluate.cloned.ClonedController
    backend: object
    terrain_id: np.ndarray  # (B,) training-family ids
    search: object  # SearchConfig
    seed: int
    beta: float
    pool: int
    record: dict = dataclasses.field(default_factory=dict)
    searches: int = 1  # DaggerConfig.label_searches
    name: str = "DAgger (mixed)"
    needs_frames: bool = True

    def reset(self, batch: int):
        self.record.clear()
        return self.clone.reset(batch)

    def act(self, state, obs):
        from search.labels import label_keys, majority_labels

        actions, state = self.clone.act(state, obs)
        active = np.flatnonzero(np.all(np.isfinite(obs.pose), axis=1))
        if len(active) == 0:
            return actions, state
        t = int(obs.step)
        lab = majority_labels(self.backend, np.asarray(obs.terrain_index)[active], obs.states[active],
                              obs.pose[active], label_keys(self.seed, self.terrain_id[active], np.full(len(active), t)),
                              self.searches, self.search, self.pool)
        for j, b in enumerate(active):
            self.record[(int(b), t)] = lab.take([j])
        take = (beta_draws(self.seed, self.terrain_id[active], t) < self.beta) & lab.labelled
        actions = np.array(actions, np.int32)
        actions[active[take]] = lab.action[take]
        return actions, state

    def plain_actions(self, state):
        return self.clone.plain_actions(state)


def visited_states(res) -> tuple[np.ndarray, np.ndarray]:
    """(episode, cycle) of every visited state: each cycle before its episode ended."""
    ep = np.concatenate([np.full(int(s), n, np.int64) for n, s in enumerate(res.steps)]) if res.n else np.zeros(0, int)
    cyc = np.concatenate([np.arange(int(s), dtype=np.int32) for s in res.steps]) if res.n else np.zeros(0, np.int32)
    return ep, cyc


def _rows(run: Run, specs, ids, ep, cyc, res, labels, iteration: int, seed: int, dcfg):
    """The dataset rows of the labelled visited states (every state's frame fused in order),
    replayed with `dcfg` (the noise stream the controller's frames were drawn from)."""
    from cloning.learn.dataset import build_dataset
    from search.traces import Episode

    episodes, keep = [], []
    for n, spec in enumerate(specs):
        sel = np.flatnonzero(ep == n)
        S = len(sel)
        lab = labels.take(sel)
        # unlabelled steps carry the executed action but are masked out (`keep`): no example
        act = np.where(lab.labelled, lab.action, res.actions[n, :S]).astype(np.int32)
        episodes.append(Episode(int(ids[n]), "autonomous", spec.to_json(), int(spec.seed), int(seed),
                                str(res.outcome[n]), res.qpos[n, :S], res.qvel[n, :S], res.poses[n, :S],
                                res.poses[n, 1:S + 1], act, np.zeros(S, np.int8), lab.footprint, np.zeros(S, np.int16),
                                lab.goal_x, np.zeros((S, 2), np.uint32), {"dagger_iteration": iteration}))
        keep.append(lab.labelled)
    return build_dataset([episodes], dcfg, names=[f"dagger-{iteration:02d}"], keep=[keep], functions=run.replay,
                         scale=run.scale)


def _label(backend, ctrl, ids, ep, cyc, qpos, qvel, pose, seed: int, search_config, pool: int, progress: bool,
           scale=None, specs=(), backend_name: str = "native", searches: int = 1):
    """The labels of the visited states: those made during the episodes (beta > 0), else
    one batch of `searches` searches per state over all of them, with the same keys (on the
    workers of `scale` where given, each with a `backend_name` backend of the terrains
    `specs`: the same labels), their majority the label (`search.labels.majority_of`)."""
    from emu_mjx.sim import RestState
    from search.labels import Labels, label_keys, label_states_sharded, majority_labels, majority_of, repeat_searches

    if isinstance(ctrl, _Mixed):
        return Labels.concatenate([ctrl.record[(int(e), int(c))] for e, c in zip(ep, cyc)])
    keys = label_keys(seed, ids[ep], cyc)
    if scale is not None:
        every = repeat_searches(searches, ep, RestState(qpos, qvel), pose, keys)
        return majority_of(label_states_sharded(specs, *every, search_config, pool, scale=scale, backend=backend_name,
                                                progress=progress), searches)
    return majority_labels(backend, ep, RestState(qpos, qvel), pose, keys, searches, search_config, pool,
                           progress=progress)


def collect_iteration(run: Run, package_dir: str, specs, ids, iteration: int, dc: DaggerConfig,
                      search_config) -> DaggerIteration:
    """Steps 1-3 of the module docstring for one iteration: the controller in `package_dir`
    drives the terrains `specs` (training-family ids `ids`), its visited states labelled.
    On MJX without the beta mixture the episodes run inside the JAX episode loop, sensing
    with the JAX replay's keys (`cloning.learn.dataset.frame_base_keys`), and the states
    are labelled in one batch of searches as large as the states; otherwise (the mixture
    needs the instructor inside the control cycle, or the native backend, or the labeller
    "map_astar", fed the harness's frames) through the harness with the numpy replay's
    noise (`frame_rng`). The labeller "policy" labels every state from its replayed row
    (`_policy_rows`), on either path."""
    from cloning.evaluate.cloned import ClonedController
    from emu_mjx import build_terrain, make_backend

    cfg = run.cfg
    terrains = [build_terrain(s) for s in specs]
    backend = make_backend(cfg.backend, terrains)
    seed, ids = dc.seed * 1000 + iteration, np.asarray(ids, np.int64)
    clone = ClonedController(package_dir, f"DAgger {iteration - 1}")
    beta = dc.beta_at(iteration)
    planner, teacher = _planner(run, dc, seed), teacher_of(run, dc)
    t0 = time.perf_counter()
    if cfg.backend == "mjx" and beta == 0 and planner is None:
        res, dcfg = drive_clone_jax(run, clone, backend, terrains, ids, seed), run.cfg.dataset_config()
        ctrl, pool = clone, dc.pool or max(int(res.steps.sum()) * dc.label_searches, 1)
    else:
        pool = dc.pool or (1024 if cfg.backend == "mjx" else 16)
        ctrl = clone if beta == 0 else _mixture(run, clone, planner or teacher, backend, ids, search_config, seed,
                                                beta, pool, dc.label_searches)
        res, dcfg = _drive_harness(run, ctrl, backend, terrains, ids, seed)
    ep, cyc = visited_states(res)
    t1 = time.perf_counter()
    runlog.log(run, f"      iteration {iteration}: drove {runlog.count(len(terrains))} terrains, "
                    f"{runlog.count(len(ep))} states ({runlog.seconds(t1 - t0)})")
    qpos, qvel, pose = res.qpos[ep, cyc], res.qvel[ep, cyc], res.poses[ep, cyc]
    table, how = None, f"pool {runlog.count(pool)}"
    if teacher is not None:  # the labels come from the replayed rows: both at once
        labels, table = _policy_rows(run, teacher, specs, ids, ep, cyc, res, iteration, seed, dcfg)
        how = f"by the teacher on its {teacher.extractor} features (replayed)"
    elif planner is None:
        labels = _label(backend, ctrl, ids, ep, cyc, qpos, qvel, pose, seed, search_config, pool, run.progress,
                        run.scale, specs, cfg.backend, dc.label_searches)
    else:
        labels = _map_label(run, ctrl, planner, terrains, ids, seed, res, ep, cyc, backend.terrains.corridors)
        how = "by the A* on the robot's map"
    t2 = time.perf_counter()
    runlog.log(run, f"      iteration {iteration}: labelled {runlog.count(int(labels.labelled.sum()))} of "
                    f"{runlog.count(len(ep))} states, {how} ({runlog.seconds(t2 - t1)})")
    table = _rows(run, specs, ids, ep, cyc, res, labels, iteration, seed, dcfg) if table is None else table
    runlog.log(run, f"      iteration {iteration}: replayed {runlog.count(table.num_rows)} rows "
                    f"({runlog.seconds(time.perf_counter() - t2)})")
    return DaggerIteration(ids[ep], cyc, qpos, qvel, pose, res.actions[ep, cyc].astype(np.int32), labels,
                           np.asarray(res.outcome, str), table)


def _planner(run: Run, dc: DaggerConfig, seed: int):
    """The map A* that labels (`cloning.app.map_labels.map_planner`) with labeller "map_astar", else None."""
    if dc.labeller != "map_astar":
        return None
    from cloning.app.map_labels import map_planner

    return map_planner(run.cfg.dataset_config(), seed)


def teacher_of(run: Run, dc: DaggerConfig):
    """The teacher that labels (`cloning.app.policy_labels.load_checked_teacher`) with labeller "policy", else None."""
    if dc.labeller != "policy":
        return None
    from cloning.app.policy_labels import load_checked_teacher

    return load_checked_teacher(dc.teacher, run.cfg.dataset_config())


def _mixture(run: Run, clone, labeller, backend, ids, search_config, seed: int, beta: float, pool: int, searches: int):
    """The controller of the beta mixture: the instructor's (`_Mixed`, `searches` per label,
    labeller None), the map A*'s (`cloning.app.map_labels.MapMixed`, labeller its planner) or
    the teacher's (`cloning.app.policy_labels.PolicyMixed`, labeller the `Teacher`)."""
    from cloning.app.map_labels import MapMixed
    from cloning.app.policy_labels import PolicyMixed, teacher_controller
    from cloning.learn.teacher import Teacher

    if labeller is None:
        return _Mixed(clone, backend, ids, search_config, seed, beta, pool, searches=searches)
    if isinstance(labeller, Teacher):
        return PolicyMixed(clone, teacher_controller(labeller, run.cfg.dataset_config()), ids, seed, beta)
    return MapMixed(clone, labeller, ids, seed, beta)


def _policy_rows(run: Run, teacher, specs, ids, ep, cyc, res, iteration: int, seed: int, dcfg):
    """(`Labels`, rows) of the labeller "policy": every visited state's row, replayed with the
    teacher's extractor too (`policy_labels.replay_config`), labelled by the teacher's choice
    on its own features of that row (`policy_labels.policy_labels`); every state is a row."""
    from cloning.app.policy_labels import executed_labels, policy_labels, replay_config
    from cloning.learn.dataset import examples, with_actions

    table = _rows(run, specs, ids, ep, cyc, res, executed_labels(res.actions[ep, cyc]), iteration, seed,
                  replay_config(dcfg, teacher))
    labels = policy_labels(teacher, examples(table, teacher.extractor)[0])
    return labels, with_actions(table, labels.action)


def _map_label(run: Run, ctrl, planner, terrains, ids, seed: int, res, ep, cyc, corridors):
    """The map A*'s labels of the visited states: those made during the episodes (beta > 0),
    else the planner fed the frames the clone saw, cycle by cycle (`map_labels.label_episodes`)."""
    from cloning.app.map_labels import MapMixed, label_episodes

    if isinstance(ctrl, MapMixed):
        return ctrl.labels(ep, cyc)
    sense, _ = _harness_sensor(run, terrains, ids, seed)
    return label_episodes(planner, sense, res, ep, cyc, np.asarray(corridors), run.progress)


def drive_clone_jax(run: Run, clone, backend, terrains, ids, seed: int):
    """The clone's episodes inside the JAX loop, every cycle's state recorded; its frames
    are those the JAX replay (`run.cfg.dataset_config()`) fuses for these episodes."""
    from cloning.evaluate.episodes_jax import TreePolicy, run_episodes_jax
    from cloning.evaluate.harness import EpisodeConfig
    from cloning.learn.dataset import frame_base_keys

    cfg = run.cfg
    keys = frame_base_keys(run.cfg.dataset_config().seed, ids, np.full(len(ids), seed))
    return run_episodes_jax(TreePolicy.from_package(clone.package_dir, clone.name), backend, terrains,
                            EpisodeConfig(step_budget=cfg.step_budget, seed=seed), sensor_cell=cfg.dataset.sensor_cell,
                            record_states=True, sense_keys=keys)


def _drive_harness(run: Run, ctrl, backend, terrains, ids, seed: int):
    """(the controller's episodes through the Python harness, every cycle's state recorded,
    with frames of the numpy replay's noise; the `DatasetConfig` that replays them)."""
    from cloning.evaluate.harness import EpisodeConfig, run_episodes

    sense, dcfg = _harness_sensor(run, terrains, ids, seed)
    res = run_episodes(ctrl, backend, np.arange(len(terrains)), EpisodeConfig(step_budget=run.cfg.step_budget, seed=seed),
                       sense=sense, progress=run.progress, record_states=True)
    return res, dcfg


def _harness_sensor(run: Run, terrains, ids, seed: int):
    """(the harness's sensing function of an iteration's episodes, episode b on terrain b,
    with the numpy replay's noise (`frame_rng`); the `DatasetConfig` that replays them)."""
    from cloning.evaluate.cloned import make_sensor
    from cloning.learn.dataset import frame_rng

    dcfg = dataclasses.replace(run.cfg.dataset_config(), backend="numpy")
    return make_sensor(terrains, cell=run.cfg.dataset.sensor_cell,
                       rng=lambda b, t: frame_rng(dcfg.seed, ids[b], seed, t)), dcfg


def save_iteration(path: str, it: DaggerIteration) -> None:
    """``<path>`` (the rows, Parquet) and ``<path>.npz`` (visited states, labels, outcomes);
    the npz first, so a present Parquet file means a complete iteration."""
    from cloning.learn.dataset import write_dataset
    from emu_mjx.files import atomic_target

    lab = {f"label_{f.name}": getattr(it.labels, f.name) for f in dataclasses.fields(it.labels)}
    with atomic_target(path + ".npz") as tmp:
        np.savez(tmp, terrain_id=it.terrain_id, cycle=it.cycle, qpos=it.qpos, qvel=it.qvel, pose=it.pose,
                 executed=it.executed, outcome=it.outcome, **lab)
    write_dataset(path, it.table)


def load_iteration(path: str) -> DaggerIteration:
    from cloning.learn.dataset import read_dataset
    from emu_mjx.files import read_npz
    from search.labels import Labels

    need, optional = Labels.array_names("label_")
    z = read_npz(path + ".npz", ("terrain_id", "cycle", "qpos", "qvel", "pose", "executed", "outcome", *need), optional)
    labels = Labels.from_arrays(z, "label_")
    return DaggerIteration(z["terrain_id"], z["cycle"], z["qpos"], z["qvel"], z["pose"], z["executed"], labels,
                           z["outcome"].astype(str), read_dataset(path))


def aggregate_iterations(base_table, iterations: list[DaggerIteration], dc: DaggerConfig):
    """(table, weights (n,) or None): the demonstrations' training rows, then every
    iteration's rows (in the footprint window if one is set; the demonstrations' columns
    only), as J48 trains on them."""
    import pyarrow as pa

    from cloning.learn.dataset import filter_footprint

    tables, weights = [base_table], [np.ones(base_table.num_rows)]
    for it in iterations:
        t, w = it.table, it.labels.weight[it.labels.labelled]
        if t.schema.names != base_table.schema.names:  # the labeller "policy"'s rows also hold its teacher's columns
            t = t.select(base_table.schema.names)
        if dc.label_footprint is not None:
            fp = it.labels.footprint[it.labels.labelled]
            inside = (fp >= dc.label_footprint[0]) & (fp <= dc.label_footprint[1])
            t, w = filter_footprint(t, *dc.label_footprint), w[inside]
        tables.append(t.replace_schema_metadata(base_table.schema.metadata))
        weights.append(w)
    table = pa.concat_tables(tables)
    if dc.weighting == "none":
        return table, None
    w_dagger = np.concatenate(weights[1:]) if len(weights) > 1 else np.zeros(0)
    scale = 1.0 / w_dagger.mean() if len(w_dagger) and w_dagger.mean() > 0 else 1.0
    return table, np.concatenate([weights[0], w_dagger * scale])


def label_search_config(run: Run):
    """The demonstrations' 1 m search settings (the labels are made with the same)."""
    return run.cfg.instructor_config().search


def _behaviour_sha(package_dir: str) -> str:
    """sha256 of what makes an exported controller act as it does: its model payload without
    the provenance (which records, e.g., how many iterations the run was asked for)."""
    import hashlib
    import json

    from emu_mjx.files import FileError, read_json

    path = os.path.join(package_dir, "emu_controller", "model.json")
    payload = read_json(path, dict, ("payload",))["payload"]
    if not isinstance(payload, dict):
        raise FileError(path, f"expected \"payload\" to be a JSON object, got {type(payload).__name__}")
    payload = dict(payload)
    payload.pop("provenance", None)
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def iteration_inputs(run: Run, dc: DaggerConfig, i: int, package_dir: str, specs, ids) -> dict:
    """What iteration i's collection depends on (its stage fingerprint); the labeller and
    its planner only where it is not the default "instructor" (a default run's finished
    iterations keep their fingerprints)."""
    dagger = {"seed": dc.seed, "beta": dc.beta_at(i),  # what collection depends on (not the weighting)
              **({"label_searches": dc.label_searches} if dc.label_searches != 1 else {})}
    planner, teacher = _planner(run, dc, dc.seed * 1000 + i), teacher_of(run, dc)
    if planner is not None:
        from cloning.app.map_labels import planner_inputs

        dagger = {**dagger, "labeller": dc.labeller, "planner": planner_inputs(planner)}
    if teacher is not None:
        from cloning.app.policy_labels import teacher_inputs

        dagger = {**dagger, "labeller": dc.labeller, "teacher": teacher_inputs(teacher)}
    return {"controller": _behaviour_sha(package_dir),
            "terrains": [s.to_json() for s in specs], "ids": [int(x) for x in ids], "dagger": dagger,
            "search": label_search_config(run).to_dict(), "backend": run.cfg.backend, "sensor_cell": run.cfg.dataset.sensor_cell,
            "step_budget": run.cfg.step_budget, "dataset": config_inputs(run.cfg.dataset_config()), "iteration": i}


def _iteration(run: Run, dc: DaggerConfig, extractor: str, i: int, package_dir: str, specs, ids) -> DaggerIteration:
    """Iteration i's collection, reused when finished before from the same inputs."""
    inputs = iteration_inputs(run, dc, i, package_dir, specs, ids)
    folder = os.path.join(run.out_dir, "dagger", extractor)
    os.makedirs(folder, exist_ok=True)
    path = os.path.join(folder, f"iter-{i:02d}.parquet")  # and its .npz (`save_iteration`): both checked on reuse
    it, reused = run.stages.reuse(f"dagger/{extractor}/{i}", inputs, path,
                                  lambda: collect_iteration(run, package_dir, specs, ids, i, dc, label_search_config(run)),
                                  save_iteration, load_iteration, also=(path + ".npz",))
    s, n = it.summary(), runlog.count
    runlog.log(run, f"    DAgger {i} ({F.EXTRACTORS[extractor].label}): {n(s['states'])} states visited, "
               f"{n(s['labelled'])} labelled ({n(s['budget'])} budget, {n(s['exhausted'])} exhausted), "
               f"episodes: {runlog.outcomes(s['episode_outcomes'])}" + _agreement_text(it.labels, dc.label_searches)
               + (" (finished before)" if reused else ""))
    return it


def _agreement_text(labels, searches: int) -> str:
    """The run log's words on the majority of `searches` per state ("" for one search)."""
    from search.labels import agreement_counts

    if searches == 1:
        return ""
    a, n = agreement_counts(labels, searches), runlog.count
    return (f"; {searches} searches per state: {n(a['unanimous'])} unanimous, {n(a['majority'])} by majority, "
            f"{n(a['tie'])} ties, agreement {a['agreement']:.1%}")


def run_dagger(run: Run, dc: DaggerConfig, training: TrainingSet, extractor: str, base: Fit) -> list[dict]:
    """The DAgger iterations of one extractor's tree, from the plain clone `base`.

    Returns one entry per iteration 0..N: {"iteration", "clone" (`training.Clone`, its
    package models/dagger-<extractor>-<i>), "examples", "leaves", "summary" (what the
    iteration collected; None for 0)}. Iteration 0's package is the plain fit exported
    with the Robot Stuck rule, as it ships."""
    from cloning.evaluate.harness import check_disjoint

    cfg = run.cfg
    all_specs = dagger_specs(cfg.train_terrains, cfg.train_seed, dc)
    for other in (run.select_specs, run.eval_specs):
        check_disjoint(all_specs, other)
    label = F.EXTRACTORS[extractor].label
    teacher_of(run, dc)  # a missing or mismatched teacher file: refused before any episode
    # what the trees depend on (not the number of iterations asked for, nor the pool)
    prov = {**training.provenance[extractor], "dagger": {k: v for k, v in dc.to_dict().items()
                                                         if k not in ("iterations", "pool")}}

    def export(fit, i):
        return export_clone(fit, extractor, True, os.path.join(run.models_dir, f"dagger-{extractor}-{i}"),
                      f"{training.instructor} / {label} / DAgger {i}", {**prov, "dagger_iteration": i}, cfg)

    def collect(i, previous, beta):  # steps 1-3 with the controller of iteration i-1 (beta: dc.beta_at(i))
        lo = (i - 1) * dc.terrains
        specs = all_specs[lo:lo + dc.terrains]
        ids = np.arange(cfg.train_terrains + lo, cfg.train_terrains + lo + len(specs))
        return _iteration(run, dc, extractor, i, previous["clone"].controller.package_dir, specs, ids)

    def fit(i, iterations):  # step 4: J48 on the demonstrations and every iteration's rows so far
        table, weights = aggregate_iterations(base.table, iterations, dc)
        t0 = time.perf_counter()
        f = fit_table(table, extractor, cfg.laplace, weights, dc.max_leaves)
        entry = {"iteration": i, "clone": export(f, i), "examples": f.examples, "leaves": f.leaves,
                 "summary": iterations[-1].summary()}
        o = f.model.options
        bound = "" if dc.max_leaves is None else f" (at most {dc.max_leaves}: -M {o['min_num_obj']} -C {o['confidence']:g})"
        runlog.log(run, f"      iteration {i}: J48 on {runlog.count(f.examples)} examples, {f.leaves} leaves{bound}, "
                        f"exported ({runlog.seconds(time.perf_counter() - t0)})")
        return entry

    first = {"iteration": 0, "clone": export(base, 0), "examples": base.examples, "leaves": base.leaves, "summary": None}
    return dagger_loop(first, collect, fit, dc.iterations, dc.beta)[0]


def select_iteration(run: Run, curve: list[dict], backend, terrains, compiled) -> int:
    """The iteration to ship, chosen on the selection terrains (never the held-out ones):
    the highest success rate, then the earliest iteration. Adds "selection_rate" to each
    entry of `curve`."""
    r = evaluate_controllers(run, "selection", [c["clone"].controller for c in curve], backend, terrains, run.cfg.select_seed,
                  False, compiled)
    for c in curve:
        res = r[c["clone"].controller.name]
        c["selection_rate"] = res.successes / max(res.n, 1)
    return max(curve, key=lambda c: (c["selection_rate"], -c["iteration"]))["iteration"]


def more_data(run: Run, training: TrainingSet, bases: dict, targets: dict) -> dict:
    """The "more data alone" comparison: each plain clone (`bases`: extractor -> `Fit`)
    retrained on its demonstrations plus `targets[extractor]` more instructor examples (as
    many as DAgger added to it), demonstrated on training-family terrains from id
    ``train_terrains`` on (DAgger's terrains first, then the next ones), one instructor run
    for all extractors. Its number of terrains is the largest 1.3 x target over the
    demonstrations' examples per terrain; where they give fewer examples than a target, all
    are used (the log and the package's provenance say so). Returns extractor -> (the
    exported `Clone`, extra examples)."""
    import math

    import pyarrow as pa

    from cloning.learn.dataset import filter_footprint

    cfg = run.cfg
    per_terrain = {ex: max(b.examples / max(cfg.train_terrains, 1), 0.5) for ex, b in bases.items()}
    m = max(1, *(math.ceil(1.3 * targets[ex] / per_terrain[ex]) for ex in bases))
    # one folder per terrain count: asking for more iterations later asks for more terrains
    _summary, shards = instruct(run, f"instruct-more-{m}", m, first=cfg.train_terrains)
    extra = replay_dataset(run, shards, f"dataset.more-{m}")
    if cfg.footprint:
        extra = filter_footprint(extra, *cfg.footprint, keep_unknown=True)
    out = {}
    for ex, base in bases.items():
        n = min(targets[ex], extra.num_rows)
        if n < targets[ex]:
            runlog.log(run, f"    more data: {m} terrains gave {extra.num_rows} examples, fewer than DAgger's "
                            f"{targets[ex]}: all used")
        rows = extra.slice(0, n).replace_schema_metadata(base.table.schema.metadata)
        fit = fit_table(pa.concat_tables([base.table, rows]), ex, cfg.laplace)
        label = F.EXTRACTORS[ex].label
        out[ex] = (export_clone(fit, ex, True, os.path.join(run.models_dir, f"more-data-{ex}"),
                          f"{training.instructor} / {label} / more data",
                          {**training.provenance[ex], "more_data": {"terrains": m, "examples": n}}, cfg), n)
    return out
