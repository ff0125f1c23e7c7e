"""The stepfield dash entirely inside JAX: sensing, world model, features, the tree, the
Robot Stuck rule and the MJX physics in one jitted `lax.scan` over control cycles,
`vmap`-ped over episodes. This is how the evaluation runs at the paper's size on a GPU.

Policies that run inside JAX (`policy_for` maps a harness controller to its own): a cloned
tree (`TreePolicy` of an exported package), Always Forward (`TreePolicy()`, no tree) and
the Default MDP baseline (`MDPPolicy`: `search.default_mdp.plan_actions` with jax.numpy on
the simulator's pose after the previous action, as the harness gives it; the two
baselines sense nothing). The A* oracle and the human console run through the harness.

The cycle is the same as `cloning.evaluate.harness.run_episodes` with a `ClonedController`:
the JAX range imager (`emu_mjx.sensors.sense`) instead of the numpy one, the same world
model, feature extractor (`cloning.core.features.step`), tree evaluator
(`cloning.core.tree.proba_from_arrays`) and stuck rule (`cloning.core.stuck`) with `xp = jax.numpy`, and
`MjxBackend.action_fn` for the atomic action. Per-run physics noise is drawn from the
same keys as `run_episodes` (so Always Forward and Default MDP give the same episodes in
both, up to the rounding of two compiled programs, which a hard contact can amplify); the
sensor noise comes from JAX keys, so a tree's episodes follow the same distribution as
the numpy path's but not the same draws.

Episode rules are those of `cloning.evaluate.harness`: success past the corridor's far end;
flipped; left the corridor; stuck = under `stuck_distance` of progress over the last
`stuck_window` cycles; else the step budget. A tree policy's episodes also record the
action without the Robot Stuck rule (argmax P(a|s)) as `EpisodeResults.plain_actions`.

Batches and compiled programs: `run_policies_jax` runs many policies on the same terrains
in one batch (P policies x N terrains episodes, in calls of at most ``max_batch``). Trees
enter the program as per-episode arguments: their `cloning.core.tree.TreeArrays` padded
to the largest `size_class` among them (node count and depth, each rounded up to a power
of two), reading one feature vector [Block Patterns, Planes and Deviations, then the
vectors of the group's other extractors (`EpisodeProgram.extractors`)] at their
extractor's offset, with the Robot Stuck rule's on/off, pf, radius and heading tolerance
as arguments too; so the cloned trees of a report, with and without the rule and at every
pf of a sweep, run in one compiled program, and each policy's episodes are those it runs
alone (the same keys). The Default MDP's margin and heading weight are per-episode
arguments too (its horizon is baked in: it sets the 8^H sequences' array shape), so its
settings of one horizon share one program and run in one batch as the trees do. A
`CompiledEpisodes` holds the programs of one backend, keyed by
the settings they bake in (frozen dataclasses compared by value, and array shapes), the
most recently used `max_size` of them; whoever owns the backend creates one and passes
it to every call that should share programs.
"""

from __future__ import annotations

import dataclasses
import json
from typing import NamedTuple

import numpy as np

from cloning.evaluate.cloned import ClonedController
from cloning.evaluate.controllers import AlwaysForward
from cloning.evaluate.harness import EpisodeConfig, EpisodeOutcome, EpisodeResults, episode_keys
from emu_mjx.compiled import CompiledCache
from emu_mjx.sensors import SENSOR_CELL
from emu_mjx.sim import padded_batch
from search.default_mdp import DefaultMDP, plan_actions

__all__ = ["TreePolicy", "MDPPolicy", "CompiledEpisodes", "policy_for", "run_policies_jax", "run_episodes_jax",
           "size_class"]


def size_class(tree) -> tuple[int, int]:
    """(nodes, depth) a `cloning.core.tree.Tree` is padded to in the JAX loop: its node
    count rounded up to a power of two (at least 8), and its depth rounded up to a power
    of two (at least 4), the number of weight propagation steps."""
    return padded_batch(tree.n_nodes, 8), padded_batch(tree.max_depth, 4)


@dataclasses.dataclass(frozen=True)
class TreePolicy:
    """A cloned controller as arrays: the tree, its extractor and missing-value mode, and
    the Robot Stuck rule (None = off). `tree=None` means Always Forward."""

    tree: object = None
    extractor: str = "planes_deviations"
    missing: str = "fractional"
    stuck: object = None
    name: str = "Always Forward"
    feature_settings: dict | None = dataclasses.field(default=None, compare=False)

    @staticmethod
    def from_package(package_dir: str, name: str | None = None, stuck_override=()) -> "TreePolicy":
        """The policy of an exported controller package (`cloning.deploy.export`), its model file
        checked by the package's own loader (checksum, schema, feature spec); ``stuck_override``
        changes the rule's settings (as `ClonedController.stuck_override`)."""
        import os

        from cloning.core.stuck import StuckParams, override_settings
        from cloning.core.tree import tree_from_dict
        from cloning.evaluate.cloned import load_runtime

        runtime = load_runtime(package_dir)
        payload = runtime.load_model_file(os.path.join(package_dir, "emu_controller", "model.json"))
        if "tree" not in payload:
            raise ValueError(f"package {package_dir!r}: holds a network (model kind 'mlp'); the JAX episode loop "
                             "runs tree packages only (`policy_for` leaves it to run_episodes)")
        st = override_settings(payload["stuck"], stuck_override)
        enabled = bool(st.pop("enabled"))
        return TreePolicy(tree_from_dict(payload["tree"]), payload["extractor"], payload["missing"],
                          StuckParams(**st) if enabled else None, name or os.path.basename(package_dir),
                          payload["feature_spec"]["settings"])

    def tree_arrays(self):
        """The tree's `TreeArrays` padded to its `size_class` (None for Always Forward)."""
        from cloning.core.tree import tree_arrays

        return None if self.tree is None else tree_arrays(self.tree, self.missing, size_class(self.tree)[0])


@dataclasses.dataclass(frozen=True)
class MDPPolicy:
    """The Default MDP baseline in the JAX loop: `search.default_mdp.plan_actions` with
    jax.numpy on the simulator's pose after the previous action (as `run_episodes` gives
    `DefaultMDP` in ``Observation.pose``) and the corridor; no sensing.

    planner: the `DefaultMDP` whose settings the episodes use and whose name the results
    carry; the program bakes in its horizon only (margin and heading_weight are traced
    arguments, so settings of one horizon share one compiled program).
    """

    planner: DefaultMDP = DefaultMDP()

    @property
    def name(self) -> str:
        return self.planner.name


def policy_for(controller) -> TreePolicy | MDPPolicy | None:
    """The JAX-loop policy of a harness controller: a `ClonedController` (its package, name
    and Robot Stuck override), `AlwaysForward` or `search.DefaultMDP`; None for a controller
    that has none (the A* oracle, the human console, a package of a network, ...), which runs
    through `run_episodes`."""
    if isinstance(controller, ClonedController):
        if controller.model_kind != "tree":  # the JAX loop evaluates trees only
            return None
        return TreePolicy.from_package(controller.package_dir, controller.name, controller.stuck_override)
    if isinstance(controller, AlwaysForward):
        return TreePolicy(name=controller.name)
    if isinstance(controller, DefaultMDP):
        return MDPPolicy(controller)
    return None


@dataclasses.dataclass(frozen=True)
class EpisodeProgram:
    """The settings an episode program bakes in (its key in `CompiledEpisodes`).

    kind: "tree" (cloned trees), "forward" (Always Forward) or "mdp" (Default MDP).
    tree: (nodes, depth, n_classes) every tree of the batch is padded to; None without trees.
    capacity: the Robot Stuck memory (positions; 1 without trees). The rule's pf, radius
      and heading tolerance are per-episode arguments.
    record_states: the program also returns every cycle's rest state.
    episode: the `EpisodeConfig` with seed 0 (the seed only enters through the keys).
    sensor_cell: m; sensors, features: `SensorParams`, `FeatureParams`.
    shapes: the shapes of one call's per-episode arguments; dtype: JAX's float.
    mdp_horizon: the Default MDP's lookahead H, None otherwise (static: the planner scores
      8^H sequences, an array shape; margin and heading weight are per-episode arguments).
    extractors: the registered extractors the trees read besides the paper's two
      (`cloning.core.features.STEP_EXTRACTORS`, always computed), in the feature vector's order.
    """

    kind: str
    tree: tuple[int, int, int] | None
    capacity: int
    record_states: bool
    episode: EpisodeConfig
    sensor_cell: float
    sensors: object
    features: object
    shapes: tuple
    dtype: str
    mdp_horizon: int | None = None
    extractors: tuple[str, ...] = ()


class _MDPArgs(NamedTuple):
    """A Default MDP's continuous settings as traced () floats (`search.default_mdp.plan_actions`
    reads these fields of a `DefaultMDP`; the horizon comes from `EpisodeProgram.mdp_horizon`)."""

    margin: object
    heading_weight: object


class _Planner(NamedTuple):
    """What `plan_actions` reads of a `DefaultMDP` inside the program: the static horizon
    and the episode's traced margin (m) and heading weight (m/rad)."""

    horizon: int
    margin: object
    heading_weight: object


class _Rule(NamedTuple):
    """A Robot Stuck rule's settings as traced arrays (`cloning.core.stuck.stuck_act` reads
    these fields of a `StuckParams`); on: () bool, off = the tree's first-maximum action."""

    on: object
    pf: object
    radius: object
    heading_tol_deg: object


class CompiledEpisodes:
    """The compiled episode programs of one MJX backend, the `max_size` most recently used.

    `compilations` counts the programs built; each compiles once (its argument shapes are
    part of its key). Share one object between the `run_policies_jax` calls on `backend`.
    """

    def __init__(self, backend, max_size: int = 8):
        self.backend = backend
        self._programs = CompiledCache(max_size)

    @property
    def max_size(self) -> int:
        return self._programs.max_size

    @property
    def compilations(self) -> int:
        return self._programs.compilations

    def __len__(self) -> int:
        return len(self._programs)

    def programs(self) -> tuple:
        """The jitted programs held, least recently used first."""
        return self._programs.values()

    def program(self, key: EpisodeProgram):
        """The jitted, vmapped episode function of `key`, built on first use."""
        return self._programs.get(key, lambda k: _episode_program(self.backend, k))


def _policy_act(s: EpisodeProgram, cam):
    """act(policy, ws, ss, qpos, hgrid, horigin, g, corridor, sense_key, t) -> (action, plain,
    ws, ss) of one episode's policy at cycle t; `policy` is (TreeArrays, feature offset,
    `_Rule`) for trees, `_MDPArgs` for the Default MDP, None for Always Forward. A tree
    reads [Block Patterns, Planes and Deviations, then ``s.extractors``' vectors] at its
    features' offset (`feature_offsets`), so trees of every extractor of the group share one
    program; plain is the tree's first-maximum action, the action without the rule (-1 for
    the baselines). Default MDP plans from the pose of the cycle's start state, which is the
    pose recorded after the previous action, with its episode's margin and heading weight;
    it and Always Forward sense nothing."""
    import jax
    import jax.numpy as jnp

    from cloning.core import features as F
    from cloning.core import stuck as ST
    from cloning.core import tree as T
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import sense
    from emu_mjx.sim import poses_from_qpos

    def act(policy, ws, ss, qpos, hgrid, horigin, g, corridor, sense_key, t):
        if s.kind == "mdp":
            pose, _ = poses_from_qpos(qpos, jnp)
            planner = _Planner(s.mdp_horizon, policy.margin, policy.heading_weight)
            return plan_actions(pose[None], corridor[None], planner, jnp)[0], jnp.int32(-1), ws, ss
        if s.kind == "forward":
            return jnp.int32(1), jnp.int32(-1), ws, ss
        tree, rule = policy
        R = quat_to_matrix(qpos[3:7], jnp)
        frame = sense(jax.random.fold_in(sense_key, t), hgrid, s.sensor_cell, horigin, qpos[:3], R, g, s.sensors)
        ws, _, vectors = F.step_vectors(ws, frame, cam, F.STEP_EXTRACTORS + s.extractors, s.features, jnp)
        x = jnp.concatenate(vectors)[None].astype(jnp.float32)
        proba = T.proba_from_arrays(tree, x, s.tree[1], jnp)[0]
        plain = jnp.argmax(proba)  # first maximum: the action without the rule
        a, _, ss1 = ST.stuck_act(ss, frame.pose, proba, jnp, rule)
        ss = jax.tree.map(lambda n, o: jnp.where(rule.on, n, o), ss1, ss)
        return jnp.where(rule.on, a, plain), plain, ws, ss

    return act


def _episode_program(backend, s: EpisodeProgram):
    """jit(vmap(episode)): episode(blocks, origin, hgrid, horigin, goal, corridor, x_end,
    qpos, qvel, keys (T, 2), sense_key, policy) -> (code (), poses (T, 3), actions (T,),
    plain (T,), active (T,)[, qpos (T, 11), qvel (T, 10)]); actions and plain are -1 and
    poses and states NaN after the end; `policy` is the episode's (`_policy_act`);
    `blocks` is the episode's slice of `backend.action_terrains()` (its block grid, or its
    boxes or height field)."""
    import jax
    import jax.numpy as jnp

    from cloning.core import stuck as ST
    from cloning.core import world_model as W
    from emu_mjx.robot import ATOMIC_ACTIONS
    from emu_mjx.sensors import camera_arrays
    from emu_mjx.sim import Outcome, classify_outcomes, poses_from_qpos, run_noise_uniforms, scale_run_noise

    cfg, physics = s.episode, backend.physics
    act = _policy_act(s, W.Camera(*camera_arrays(s.sensors)))
    speeds = jnp.asarray(np.array([(a.left, a.right) for a in ATOMIC_ACTIONS]) * backend.robot.max_wheel_speed)
    one = backend.action_fn()
    W_ = cfg.stuck_window

    def episode(blocks, origin, hgrid, horigin, g, corridor, x_end, qpos, qvel, keys, sense_key, policy):
        ws = W.init_state(s.features.world, jnp)
        ss = ST.stuck_init(s.capacity, jnp)
        hist = jnp.tile(qpos[None, :2], (W_ + 1, 1))

        def cycle(carry, t):
            qpos, qvel, ws, ss, hist, code = carry
            a, plain, ws, ss = act(policy, ws, ss, qpos, hgrid, horigin, g, corridor, sense_key, t)
            noise = scale_run_noise(run_noise_uniforms(keys[t]), physics, jnp)
            q1, v1, _ = one(blocks, origin, qpos, qvel, speeds[a] * noise[1:3], noise[0])
            pose, _ = poses_from_qpos(q1, jnp)
            hist1 = jnp.concatenate([hist[1:], q1[None, :2]])
            # the shared per-action outcomes; a single action's no-motion is not episode stuck
            new = classify_outcomes(qpos[None], q1[None], v1[None], corridor[None], x_end[None], jnp)[0]
            new = jnp.where(new == int(Outcome.STUCK), 0, new).astype(jnp.int32)
            moved = jnp.hypot(*(hist1[-1] - hist1[0]))
            new = jnp.where((new == 0) & (t + 1 >= W_) & (moved < cfg.stuck_distance), int(EpisodeOutcome.STUCK), new)
            active = code == 0
            keep = lambda n, o: jnp.where(active, n, o)  # noqa: E731
            carry = (keep(q1, qpos), keep(v1, qvel), jax.tree.map(keep, ws, carry[2]), jax.tree.map(keep, ss, carry[3]),
                     keep(hist1, hist), keep(new, code))
            out = (jnp.where(active, pose, jnp.nan), jnp.where(active, a, -1), jnp.where(active, plain, -1), active)
            if s.record_states:
                out += (jnp.where(active, q1, jnp.nan), jnp.where(active, v1, jnp.nan))
            return carry, out

        carry, out = jax.lax.scan(cycle, (qpos, qvel, ws, ss, hist, jnp.int32(0)), jnp.arange(cfg.step_budget))
        return (carry[-1], *out)

    return jax.jit(jax.vmap(episode))


def _episode_inputs(backend, terrains, config: EpisodeConfig, sensor_cell: float, first_episode: int = 0,
                    sense_keys=None):
    """(the 11 per-terrain arguments of the episode program, the start `StepResult`);
    terrain b's episode draws the keys of episode first_episode + b (as `run_episodes`);
    sense_keys: (N, 2) uint32 its sensor key instead (None: the loop's own)."""
    import jax
    import jax.numpy as jnp

    tb = backend.terrains
    N = len(terrains)
    idx = np.arange(N)
    ids = first_episode + idx
    grids = [t.height_grid(sensor_cell) for t in terrains]
    shape = tuple(np.max([g[0].shape for g in grids], axis=0))
    heights = np.zeros((N,) + shape, np.float32)
    for i, (h, _) in enumerate(grids):
        heights[i, : h.shape[0], : h.shape[1]] = h
    h_origin = np.array([g[1] for g in grids], np.float32)
    goal = np.c_[tb.corridors, np.zeros(N)].astype(np.float32)
    rest = backend.teleport(idx, tb.starts, episode_keys(config.seed, 10**6, ids))
    step_keys = jnp.asarray(np.stack([episode_keys(config.seed, t, ids) for t in range(config.step_budget)], 1))  # (N, T, 2)
    if sense_keys is None:
        sense_keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(config.seed + 7919), i))(jnp.asarray(ids))
    elif np.shape(sense_keys) != (N, 2):
        raise ValueError(f"sense_keys: expected ({N}, 2) uint32 keys, one per terrain, got shape {np.shape(sense_keys)}")
    f = _float()
    args = (backend.action_terrains(), jnp.asarray(tb.origins, f), jnp.asarray(heights), jnp.asarray(h_origin),
            jnp.asarray(goal), jnp.asarray(tb.corridors, f), jnp.asarray(tb.x_end, f),
            jnp.asarray(rest.state.qpos, f), jnp.asarray(rest.state.qvel, f), step_keys,
            jnp.asarray(sense_keys, jnp.uint32))
    return args, rest


def _kind(policy) -> str:
    if isinstance(policy, MDPPolicy):
        return "mdp"
    if not isinstance(policy, TreePolicy):
        raise TypeError(f"policy: expected a TreePolicy or an MDPPolicy (see policy_for), got {policy!r}")
    return "forward" if policy.tree is None else "tree"


def _check_tree(policy: TreePolicy, fp) -> None:
    """Refuse a tree whose features are not its extractor's under `fp`, naming the policy."""
    from cloning.core import features as F

    spec = F.extractor(policy.extractor).spec(fp)
    if policy.tree.n_features != len(spec):
        raise ValueError(f"policy {policy.name!r}: the tree takes {policy.tree.n_features} features, "
                         f"the {policy.extractor} extractor gives {len(spec)}")
    if policy.feature_settings is not None and json.loads(json.dumps(spec.settings)) != policy.feature_settings:
        raise ValueError(f"feature_params: the policy {policy.name!r} was trained with other feature settings; "
                         "pass the matching FeatureParams")


def feature_offsets(extractors: tuple[str, ...], fp) -> dict[str, int]:
    """extractor -> the offset of its vector in the episode program's feature vector: the
    paper's two (`STEP_EXTRACTORS`: 0 and 484), then `extractors`' vectors in order."""
    from cloning.core import features as F

    out, at = {}, 0
    for name in F.STEP_EXTRACTORS + tuple(extractors):
        out[name] = at
        at += F.extractor(name).size(fp)
    return out


def _extra_extractors(policies) -> tuple[str, ...]:
    """The extractors of `policies`' trees besides the paper's two, in first-seen order."""
    from cloning.core import features as F

    return tuple(dict.fromkeys(p.extractor for p in policies if p.extractor not in F.STEP_EXTRACTORS))


def _tree_args(policies, fp):
    """(nodes, depth) the trees of `policies` are padded to, and each one's (TreeArrays of
    that size, its features' offset (`feature_offsets` of `_extra_extractors`) added to its
    split features; `_Rule`)."""
    from cloning.core.tree import tree_arrays

    nodes = max(size_class(p.tree)[0] for p in policies)
    depth = max(size_class(p.tree)[1] for p in policies)
    offset = feature_offsets(_extra_extractors(policies), fp)
    out = []
    for p in policies:
        _check_tree(p, fp)
        a = tree_arrays(p.tree, p.missing, nodes)
        a = a._replace(split_feature=a.split_feature + np.int32(offset[p.extractor]))
        st = p.stuck
        values = (st.pf, st.radius, st.heading_tol_deg) if st is not None else (1.0, 1.0, 1.0)
        out.append((a, _Rule(np.bool_(st is not None), *(np.float32(v) for v in values))))
    return (nodes, depth), out


def _mdp_args(policies) -> tuple[list, list[int]]:
    """The distinct (margin, heading_weight) of `policies`' planners as `_MDPArgs` of JAX's
    float, first-seen order, and each policy's index into them (equal settings, whatever
    the names, run one set of episodes)."""
    f = _float()
    settings = [(float(p.planner.margin), float(p.planner.heading_weight)) for p in policies]
    unique = list(dict.fromkeys(settings))
    return [_MDPArgs(*(np.asarray(v, f) for v in u)) for u in unique], [unique.index(v) for v in settings]


def _group_key(policy) -> tuple:
    """What a policy's program bakes in: (kind, n_classes, Robot Stuck capacity, MDP horizon)."""
    if isinstance(policy, MDPPolicy):
        return "mdp", None, 1, int(policy.planner.horizon)
    if not isinstance(policy, TreePolicy):
        raise TypeError(f"policy: expected a TreePolicy or an MDPPolicy (see policy_for), got {policy!r}")
    if policy.tree is None:
        return "forward", None, 1, None
    from cloning.core.stuck import StuckParams

    # a tree without the rule joins the trees with the default memory (its rule is switched off)
    return "tree", policy.tree.n_classes, (policy.stuck or StuckParams()).capacity, None


def _run_group(compiled, key: EpisodeProgram, args, policy_args, n_terrains: int, max_batch: int) -> list:
    """The program of `key` over every (policy, terrain) pair, P x N episodes (policy-major;
    P = 1 without `policy_args`) in calls of one padded size of at most `max_batch`, so one
    compile serves them: each output (P x N, ...) as numpy."""
    import jax
    import jax.numpy as jnp

    E = (1 if policy_args is None else len(policy_args)) * n_terrains
    size = min(padded_batch(E, 8), padded_batch(max_batch, 8))
    # the program's key holds a call's shapes, not the terrain set's: evaluations on other
    # numbers of terrains (selection, validation, held-out) share it
    shapes = tuple((size, *a.shape[1:]) for a in jax.tree.leaves(args))
    run = compiled.program(dataclasses.replace(key, shapes=shapes))
    stacked = None if policy_args is None else jax.tree.map(lambda *a: np.stack(a), *policy_args)
    outs = []
    for e0 in range(0, E, size):
        e = np.minimum(np.arange(e0, e0 + size), E - 1)  # the last call repeats its last episode
        t = jnp.asarray(e % n_terrains)
        pol = None if stacked is None else jax.tree.map(lambda a: jnp.asarray(a[e // n_terrains]), stacked)
        res = run(*jax.tree.map(lambda a: a[t], args), pol)
        outs.append([np.asarray(r)[: min(size, E - e0)] for r in res])
    return [np.concatenate(o) for o in zip(*outs)]


def _results(name: str, res: list, j: int, n: int, rest, tree: bool) -> EpisodeResults:
    """Policy j's `EpisodeResults` from a group's outputs (`_run_group`)."""
    code, poses, actions, plain, active, *states = (r[j * n:(j + 1) * n] for r in res)
    # an episode still going after the last cycle spent the step budget
    outcome = np.array([EpisodeOutcome(int(c) or EpisodeOutcome.BUDGET).label for c in code])
    steps = active.sum(1).astype(np.int32)
    all_poses = np.concatenate([rest.pose[:, None], poses.astype(np.float64)], 1)
    qpos = qvel = None
    if states:
        qpos = np.concatenate([rest.state.qpos[:, None], states[0].astype(np.float64)], 1)
        qvel = np.concatenate([rest.state.qvel[:, None], states[1].astype(np.float64)], 1)
    return EpisodeResults(name, outcome, steps, all_poses, actions.astype(np.int32),
                          plain.astype(np.int32) if tree else None, qpos, qvel)


def run_policies_jax(policies, backend, terrains, config: EpisodeConfig = EpisodeConfig(), *,
                     sensor_cell: float = SENSOR_CELL, sensor_params=None, feature_params=None,
                     compiled: CompiledEpisodes | None = None, first_episode: int = 0, record_states: bool = False,
                     sense_keys=None, max_batch: int = 4096) -> list[EpisodeResults]:
    """One episode per terrain of `backend` (an `MjxBackend` built from `terrains`) for each
    policy, all in one batch: the cloned trees (of either extractor, any size class, with
    or without the Robot Stuck rule, any pf) share one compiled program, Always Forward one,
    and the Default MDP one per horizon (any margin and heading weight). A policy's
    episodes are those it runs alone: the same simulator and sensor keys per terrain.

    policies: `TreePolicy`s and `MDPPolicy`s (`policy_for` gives a harness controller's).
    compiled: the `CompiledEpisodes` of `backend`, shared by the calls that should reuse
      programs; None builds the programs for this call alone.
    first_episode: these are episodes first_episode, first_episode + 1, ... of a larger run
      (their simulator and sensor keys are that run's; `run_episodes`' argument of the name).
    record_states: also keep every cycle's rest state (`EpisodeResults.qpos`, ``qvel``).
    sense_keys: (N, 2) uint32, each terrain's sensor key (cycle t senses with
      ``fold_in(key, t)``); None: the loop's own, from the episode seed.
    max_batch: most episodes per program call (their memory is the limit).
    Returns per policy, in order, the same `EpisodeResults` as
    `cloning.evaluate.harness.run_episodes`, with `plain_actions` (argmax of the tree's
    P(a|s), before the Robot Stuck penalty) for a tree, None for the baselines.
    """

    from cloning.core import features as F
    from emu_mjx.sensors import SensorParams

    compiled = CompiledEpisodes(backend, max_size=3) if compiled is None else compiled
    if compiled.backend is not backend:
        raise ValueError("compiled: the CompiledEpisodes of another backend")
    if not (isinstance(first_episode, (int, np.integer)) and first_episode >= 0):
        raise ValueError(f"first_episode: expected an integer >= 0, got {first_episode!r}")
    if int(max_batch) < 1:
        raise ValueError(f"max_batch: expected >= 1 episodes per call, got {max_batch}")
    policies = list(policies)
    groups: dict = {}
    for i, p in enumerate(policies):
        groups.setdefault(_group_key(p), []).append(i)
    sp, fp = sensor_params or SensorParams(), feature_params or F.FeatureParams()
    args, rest = _episode_inputs(backend, terrains, config, sensor_cell, int(first_episode), sense_keys)
    base = EpisodeProgram("forward", None, 1, bool(record_states), dataclasses.replace(config, seed=0), float(sensor_cell),
                    sp, fp, (), str(_float()))
    out: list = [None] * len(policies)
    for (kind, classes, capacity, horizon), at in groups.items():
        key = dataclasses.replace(base, kind=kind, capacity=capacity, mdp_horizon=horizon)
        if kind != "tree":  # Always Forward: one set of episodes; Default MDP: one per settings
            mdp_args, which = _mdp_args([policies[i] for i in at]) if kind == "mdp" else (None, [0] * len(at))
            res = _run_group(compiled, key, args, mdp_args, len(terrains), max_batch)
            for i, j in zip(at, which):
                out[i] = _results(policies[i].name, res, j, len(terrains), rest, False)
            continue
        (nodes, depth), pol_args = _tree_args([policies[i] for i in at], fp)
        key = dataclasses.replace(key, tree=(nodes, depth, classes), extractors=_extra_extractors([policies[i] for i in at]))
        res = _run_group(compiled, key, args, pol_args, len(terrains), max_batch)
        for j, i in enumerate(at):
            out[i] = _results(policies[i].name, res, j, len(terrains), rest, True)
    return out


def run_episodes_jax(policy: TreePolicy | MDPPolicy, backend, terrains, config: EpisodeConfig = EpisodeConfig(),
                     **kwargs) -> EpisodeResults:
    """`run_policies_jax` of one policy (the same keyword arguments)."""
    return run_policies_jax([policy], backend, terrains, config, **kwargs)[0]


def _float():
    import jax.numpy as jnp

    return jnp.zeros(()).dtype
