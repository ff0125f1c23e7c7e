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

Compiled programs: a tree enters the program as arguments, its `cloning.core.tree.TreeArrays`
padded to its size class (`size_class`: node count and depth, each rounded up to a power
of two), so every tree of one size class runs in one compiled program. A
`CompiledEpisodes` holds the programs of one backend, keyed by the settings they bake in
(frozen dataclasses compared by value, and array shapes), the most recently used
`max_size` of them; whoever owns the backend creates one and passes it to every
`run_episodes_jax` call that should share programs.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from cloning.evaluate.cloned import ClonedController
from cloning.evaluate.controllers import AlwaysForward
from cloning.evaluate.harness import EpisodeConfig, EpisodeOutcome, EpisodeResults, _keys
from emu_mjx.compiled import CompiledCache
from emu_mjx.sim import padded_batch
from search.default_mdp import DefaultMDP, plan_actions

__all__ = ["TreePolicy", "MDPPolicy", "CompiledEpisodes", "policy_for", "run_episodes_jax", "size_class"]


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

    planner: the `DefaultMDP` whose settings (horizon, margin, heading_weight) the program
    bakes in, and whose name the results carry.
    """

    planner: DefaultMDP = DefaultMDP()

    @property
    def name(self) -> str:
        return self.planner.name


def policy_for(controller) -> TreePolicy | MDPPolicy | None:
    """The JAX-loop policy of a harness controller: a `ClonedController` (its package, name
    and Robot Stuck override), `AlwaysForward` or `search.DefaultMDP`; None for a controller
    that has none (the A* oracle, the human console, ...), which runs through `run_episodes`."""
    if isinstance(controller, ClonedController):
        return TreePolicy.from_package(controller.package_dir, controller.name, controller.stuck_override)
    if isinstance(controller, AlwaysForward):
        return TreePolicy(name=controller.name)
    if isinstance(controller, DefaultMDP):
        return MDPPolicy(controller)
    return None


@dataclasses.dataclass(frozen=True)
class _Program:
    """The settings an episode program bakes in (its key in `CompiledEpisodes`).

    tree: (nodes, depth, n_classes) of the padded tree, None for Always Forward and Default MDP.
    extractor, stuck: the policy's feature vector and Robot Stuck rule (None without a tree).
    episode: the `EpisodeConfig` with seed 0 (the seed only enters through the keys).
    sensor_cell: m; sensors, features: `SensorParams`, `FeatureParams`.
    shapes: the shapes of the program's arguments (terrains, batch); dtype: JAX's float.
    mdp: the Default MDP's settings (a `DefaultMDP` with its default name), None for the
      tree policies.
    """

    tree: tuple[int, int, int] | None
    extractor: str | None
    stuck: object
    episode: EpisodeConfig
    sensor_cell: float
    sensors: object
    features: object
    shapes: tuple
    dtype: str
    mdp: DefaultMDP | None = None


class CompiledEpisodes:
    """The compiled episode programs of one MJX backend, the `max_size` most recently used.

    `compilations` counts the programs built; each compiles once (its argument shapes are
    part of its key). Share one object between the `run_episodes_jax` calls on `backend`.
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

    def program(self, key: _Program):
        """The jitted, vmapped episode function of `key`, built on first use."""
        return self._programs.get(key, lambda k: _episode_program(self.backend, k))


def _episode_program(backend, s: _Program):
    """jit(vmap(episode)): episode(blocks, origin, hgrid, horigin, goal, corridor, x_end,
    qpos, qvel, keys (T, 2), sense_key, tree) -> (code (), poses (T, 3), actions (T,),
    plain (T,), active (T,)); plain: argmax of the tree's P(a|s), the action without the
    Robot Stuck rule (-1 for Always Forward and Default MDP); actions and plain are -1
    after the end. Default MDP plans from the pose of the cycle's start state, which is
    the pose recorded after the previous action; it and Always Forward sense nothing.
    `tree` (`TreeArrays`, or None) is shared by all episodes; `blocks` is the episode's
    slice of `backend.action_terrains()` (its block grid, or its boxes or height field)."""
    import jax
    import jax.numpy as jnp

    from cloning.core import features as F
    from cloning.core import stuck as ST
    from cloning.core import tree as T
    from cloning.core import world_model as W
    from emu_mjx.robot import ATOMIC_ACTIONS
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import camera_arrays, sense
    from emu_mjx.sim import Outcome, classify_outcomes, poses_from_qpos, run_noise_uniforms, scale_run_noise

    sp, fp, cfg, physics = s.sensors, s.features, s.episode, backend.physics
    cam = W.Camera(*camera_arrays(sp))
    speeds = jnp.asarray(np.array([(a.left, a.right) for a in ATOMIC_ACTIONS]) * backend.robot.max_wheel_speed)
    one = backend.action_fn()
    W_ = cfg.stuck_window

    def act(tree, ws, ss, qpos, hgrid, horigin, g, corridor, sense_key, t):
        if s.mdp is not None:
            pose, _ = poses_from_qpos(qpos, jnp)
            return plan_actions(pose[None], corridor[None], s.mdp, jnp)[0], jnp.int32(-1), ws, ss
        if s.tree is None:
            return jnp.int32(1), jnp.int32(-1), ws, ss
        R = quat_to_matrix(qpos[3:7], jnp)
        frame = sense(jax.random.fold_in(sense_key, t), hgrid, s.sensor_cell, horigin, qpos[:3], R, g, sp)
        ws, _, bp, pd = F.step(ws, frame, cam, fp, jnp)
        x = pd if s.extractor == "planes_deviations" else bp
        proba = T.proba_from_arrays(tree, x[None].astype(jnp.float32), s.tree[1], jnp)[0]
        plain = jnp.argmax(proba)  # first maximum: the action without the rule
        if s.stuck is not None:
            a, _, ss = ST.stuck_act(ss, frame.pose, proba, jnp, s.stuck)
            return a, plain, ws, ss
        return plain, plain, ws, ss

    def episode(blocks, origin, hgrid, horigin, g, corridor, x_end, qpos, qvel, keys, sense_key, tree):
        ws = W.init_state(fp.world, jnp)
        ss = ST.stuck_init(s.stuck.capacity if s.stuck else 1, jnp)
        hist = jnp.tile(qpos[None, :2], (W_ + 1, 1))

        def cycle(carry, t):
            qpos, qvel, ws, ss, hist, code = carry
            a, plain, ws, ss = act(tree, ws, ss, qpos, hgrid, horigin, g, corridor, sense_key, t)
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
            carry = (jnp.where(active, q1, qpos), jnp.where(active, v1, qvel),
                     jax.tree.map(lambda n, o: jnp.where(active, n, o), ws, carry[2]),
                     jax.tree.map(lambda n, o: jnp.where(active, n, o), ss, carry[3]),
                     jnp.where(active, hist1, hist), jnp.where(active, new, code))
            return carry, (jnp.where(active, pose, jnp.nan), jnp.where(active, a, -1),
                           jnp.where(active, plain, -1), active)

        code0 = jnp.int32(0)
        (qpos, qvel, ws, ss, hist, code), (poses, actions, plain, active) = jax.lax.scan(
            cycle, (qpos, qvel, ws, ss, hist, code0), jnp.arange(cfg.step_budget))
        return code, poses, actions, plain, active

    return jax.jit(jax.vmap(episode, in_axes=(0,) * 11 + (None,)))


def _episode_inputs(backend, terrains, config: EpisodeConfig, sensor_cell: float, first_episode: int = 0):
    """(the 11 per-episode arguments of the episode program, the start `StepResult`);
    episode b draws the keys of episode first_episode + b (as `run_episodes`)."""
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
    rest = backend.teleport(idx, tb.starts, _keys(config.seed, 10**6, ids))
    step_keys = jnp.asarray(np.stack([_keys(config.seed, t, ids) for t in range(config.step_budget)], 1))  # (N, T, 2)
    f = _float()
    args = (backend.action_terrains(), jnp.asarray(tb.origins, f), jnp.asarray(heights), jnp.asarray(h_origin),
            jnp.asarray(goal), jnp.asarray(tb.corridors, f), jnp.asarray(tb.x_end, f),
            jnp.asarray(rest.state.qpos, f), jnp.asarray(rest.state.qvel, f), step_keys,
            jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(config.seed + 7919), i))(jnp.asarray(ids)))
    return args, rest


def _program_key(policy: TreePolicy | MDPPolicy, config: EpisodeConfig, sensor_cell: float, sp, fp,
                 args) -> _Program:
    """The `_Program` of one `run_episodes_jax` call; checks the tree's feature count."""
    import jax

    from cloning.core import features as F

    tree, extractor, stuck, mdp = None, None, None, None
    if isinstance(policy, MDPPolicy):
        p = policy.planner
        mdp = DefaultMDP(int(p.horizon), float(p.margin), float(p.heading_weight))  # the name bakes in nothing
    elif policy.tree is not None:
        spec = F.extractor(policy.extractor).spec(fp)
        if policy.tree.n_features != len(spec):
            raise ValueError(f"policy {policy.name!r}: the tree takes {policy.tree.n_features} features, "
                             f"the {policy.extractor} extractor gives {len(spec)}")
        tree, extractor, stuck = (*size_class(policy.tree), policy.tree.n_classes), policy.extractor, policy.stuck
    return _Program(tree, extractor, stuck, dataclasses.replace(config, seed=0), float(sensor_cell), sp, fp,
                    tuple(tuple(a.shape) for a in jax.tree.leaves(args)), str(_float()), mdp)


def run_episodes_jax(policy: TreePolicy | MDPPolicy, backend, terrains, config: EpisodeConfig = EpisodeConfig(), *,
                     sensor_cell: float = 0.01, sensor_params=None, feature_params=None,
                     compiled: CompiledEpisodes | None = None, first_episode: int = 0) -> EpisodeResults:
    """One episode per terrain of `backend` (an `MjxBackend` built from `terrains`).

    policy: a `TreePolicy` (a cloned tree, or Always Forward) or an `MDPPolicy`
      (`policy_for` gives the one of a harness controller).
    compiled: the `CompiledEpisodes` of `backend`, shared by the calls that should reuse
      programs; None builds the program for this call alone.
    first_episode: these are episodes first_episode, first_episode + 1, ... of a larger run
      (their simulator and sensor keys are that run's; `run_episodes`' argument of the name).
    Returns the same `EpisodeResults` as `cloning.evaluate.harness.run_episodes`, with
    `plain_actions` (argmax of the tree's P(a|s), before the Robot Stuck penalty) for a
    tree policy, None for Always Forward and Default MDP.
    """
    from cloning.core import features as F
    from emu_mjx.sensors import SensorParams

    if not isinstance(policy, (TreePolicy, MDPPolicy)):
        raise TypeError(f"policy: expected a TreePolicy or an MDPPolicy (see policy_for), got {policy!r}")
    has_tree = isinstance(policy, TreePolicy) and policy.tree is not None
    settings = policy.feature_settings if isinstance(policy, TreePolicy) else None
    compiled = CompiledEpisodes(backend, max_size=1) if compiled is None else compiled
    if compiled.backend is not backend:
        raise ValueError("compiled: the CompiledEpisodes of another backend")
    sp = sensor_params or SensorParams()
    fp = feature_params or F.FeatureParams()
    if settings is not None and json.loads(json.dumps(F._settings(fp))) != settings:
        raise ValueError(f"feature_params: the policy {policy.name!r} was trained with other feature settings; "
                         "pass the matching FeatureParams")
    if not (isinstance(first_episode, (int, np.integer)) and first_episode >= 0):
        raise ValueError(f"first_episode: expected an integer >= 0, got {first_episode!r}")
    args, rest = _episode_inputs(backend, terrains, config, sensor_cell, int(first_episode))
    run = compiled.program(_program_key(policy, config, sensor_cell, sp, fp, args))
    code, poses, actions, plain, active = run(*args, policy.tree_arrays() if has_tree else None)
    # an episode still going after the last cycle spent the step budget
    outcome = np.array([EpisodeOutcome(int(c) or EpisodeOutcome.BUDGET).label for c in np.asarray(code)])
    steps = np.asarray(active).sum(1).astype(np.int32)
    all_poses = np.concatenate([rest.pose[:, None], np.asarray(poses, np.float64)], 1)
    plain = np.asarray(plain, np.int32) if has_tree else None
    return EpisodeResults(policy.name, outcome, steps, all_poses, np.asarray(actions, np.int32), plain)


def _float():
    import jax.numpy as jnp

    return jnp.zeros(()).dtype
