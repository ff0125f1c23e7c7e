"""The stepfield dash entirely inside JAX: sensing, world model, features, the tree, the
Robot Stuck rule and the MJX physics in one jitted `lax.scan` over control cycles,
`vmap`-ped over episodes. This is how the evaluation runs at the paper's size on a GPU.

The cycle is the same as `cloning.evaluate.harness.run_episodes` with a `ClonedController`:
the JAX range imager (`emu_mjx.sensors.sense`) instead of the numpy one, the same world
model, feature extractor (`cloning.core.features.step`), tree evaluator
(`cloning.core.tree.predict_proba`) and stuck rule (`cloning.core.stuck`) with `xp = jax.numpy`, and
`MjxBackend.action_fn` for the atomic action. Per-run physics noise is drawn from the
same keys as `run_episodes` (so Always Forward gives identical episodes in both); the
sensor noise comes from JAX keys, so a tree's episodes follow the same distribution as
the numpy path's but not the same draws.

Episode rules are those of `cloning.evaluate.harness`: success past the corridor's far end;
flipped; left the corridor; stuck = under `stuck_distance` of progress over the last
`stuck_window` cycles; else the step budget.
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np

from cloning.evaluate.harness import SUCCESS, EpisodeConfig, EpisodeResults, _keys

__all__ = ["TreePolicy", "run_episodes_jax"]

_CODES = {1: SUCCESS, 2: "flipped", 3: "stuck", 4: "left_corridor", 5: "budget"}
_COMPILED: dict = {}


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
    def from_package(package_dir: str, name: str | None = None) -> "TreePolicy":
        """The policy of an exported controller package (`cloning.deploy.export`), its model file
        checked by the package's own loader (checksum, schema, feature spec)."""
        import os

        from cloning.core.stuck import StuckParams
        from cloning.core.tree import tree_from_dict
        from cloning.evaluate.cloned import load_runtime

        runtime = load_runtime(package_dir)
        payload = runtime.load_model_file(os.path.join(package_dir, "emu_controller", "model.json"))
        st = dict(payload["stuck"])
        enabled = bool(st.pop("enabled"))
        return TreePolicy(tree_from_dict(payload["tree"]), payload["extractor"], payload["missing"],
                          StuckParams(**st) if enabled else None, name or os.path.basename(package_dir),
                          payload["feature_spec"]["settings"])


def run_episodes_jax(policy: TreePolicy, backend, terrains, config: EpisodeConfig = EpisodeConfig(), *,
                     sensor_cell: float = 0.01, sensor_params=None, feature_params=None) -> EpisodeResults:
    """One episode per terrain of `backend` (an `MjxBackend` built from `terrains`).

    Returns the same `EpisodeResults` as `cloning.evaluate.harness.run_episodes`.
    """
    import jax
    import jax.numpy as jnp

    from cloning.core import features as F
    from cloning.core import stuck as ST
    from cloning.core import tree as T
    from cloning.core import world_model as W
    from emu_mjx.robot import ATOMIC_ACTIONS
    from emu_mjx.scene import quat_to_matrix
    from emu_mjx.sensors import SensorParams, camera_arrays, sense
    from emu_mjx.sim import Outcome, classify_outcomes, poses_from_qpos, run_noise_uniforms, scale_run_noise

    sp = sensor_params or SensorParams()
    fp = feature_params or F.FeatureParams()
    if policy.feature_settings is not None and json.loads(json.dumps(F._settings(fp))) != policy.feature_settings:
        raise ValueError(f"feature_params: the policy {policy.name!r} was trained with other feature settings; "
                         "pass the matching FeatureParams")
    cam = W.Camera(*camera_arrays(sp))
    physics, robot, tb = backend.physics, backend.robot, backend.terrains
    N, T_ = len(terrains), config.step_budget
    idx = np.arange(N)
    grids = [t.height_grid(sensor_cell) for t in terrains]
    shape = tuple(np.max([g[0].shape for g in grids], axis=0))
    heights = np.zeros((N,) + shape, np.float32)
    for i, (h, _) in enumerate(grids):
        heights[i, : h.shape[0], : h.shape[1]] = h
    h_origin = np.array([g[1] for g in grids], np.float32)
    goal = np.c_[tb.corridors, np.zeros(N)].astype(np.float32)

    rest = backend.teleport(idx, tb.starts, _keys(config.seed, 10**6, idx))
    speeds = jnp.asarray(np.array([(a.left, a.right) for a in ATOMIC_ACTIONS]) * robot.max_wheel_speed)
    step_keys = jnp.asarray(np.stack([_keys(config.seed, t, idx) for t in range(T_)], 1))  # (N, T, 2)
    one = backend.action_fn()
    use_tree = policy.tree is not None
    W_ = config.stuck_window

    def episode(blocks, origin, hgrid, horigin, g, corridor, x_end, qpos, qvel, keys, sense_key):
        ws = W.init_state(fp.world, jnp)
        ss = ST.stuck_init(policy.stuck.capacity if policy.stuck else 1, jnp)
        hist = jnp.tile(qpos[None, :2], (W_ + 1, 1))

        def cycle(carry, t):
            qpos, qvel, ws, ss, hist, code = carry
            if use_tree:
                R = quat_to_matrix(qpos[3:7], jnp)
                frame = sense(jax.random.fold_in(sense_key, t), hgrid, sensor_cell, horigin, qpos[:3], R, g, sp)
                ws, _, bp, pd = F.step(ws, frame, cam, fp, jnp)
                x = pd if policy.extractor == "planes_deviations" else bp
                proba = T.predict_proba(policy.tree, x[None].astype(jnp.float32), jnp, policy.missing)[0]
                if policy.stuck is not None:
                    a, _, ss = ST.stuck_act(ss, frame.pose, proba, jnp, policy.stuck)
                else:
                    a = jnp.argmax(proba)
            else:
                a = jnp.int32(1)
            noise = scale_run_noise(run_noise_uniforms(keys[t]), physics, jnp)
            q1, v1, _ = one(blocks, origin, qpos, qvel, speeds[a] * noise[1:3], noise[0])
            pose, _ = poses_from_qpos(q1, jnp)
            hist1 = jnp.concatenate([hist[1:], q1[None, :2]])
            # the shared per-action outcomes; a single action's no-motion is not episode stuck
            new = classify_outcomes(qpos[None], q1[None], v1[None], corridor[None], x_end[None], jnp)[0]
            new = jnp.where(new == int(Outcome.STUCK), 0, new).astype(jnp.int32)
            moved = jnp.hypot(*(hist1[-1] - hist1[0]))
            new = jnp.where((new == 0) & (t + 1 >= W_) & (moved < config.stuck_distance), 3, new)
            active = code == 0
            carry = (jnp.where(active, q1, qpos), jnp.where(active, v1, qvel),
                     jax.tree.map(lambda n, o: jnp.where(active, n, o), ws, carry[2]),
                     jax.tree.map(lambda n, o: jnp.where(active, n, o), ss, carry[3]),
                     jnp.where(active, hist1, hist), jnp.where(active, new, code))
            return carry, (jnp.where(active, pose, jnp.nan), jnp.where(active, a, -1), active)

        code0 = jnp.int32(0)
        (qpos, qvel, ws, ss, hist, code), (poses, actions, active) = jax.lax.scan(
            cycle, (qpos, qvel, ws, ss, hist, code0), jnp.arange(T_))
        return code, poses, actions, active

    f = _float()
    # One compile per (backend, policy, batch, settings): repeated calls reuse it.
    key = (id(backend), id(policy), N, heights.shape, config, sensor_cell, sp, fp)
    run = _COMPILED.get(key)
    if run is None:
        run = _COMPILED[key] = jax.jit(jax.vmap(episode))
    code, poses, actions, active = run(
        jnp.asarray(tb.blocks, f), jnp.asarray(tb.origins, f), jnp.asarray(heights), jnp.asarray(h_origin),
        jnp.asarray(goal), jnp.asarray(tb.corridors, f), jnp.asarray(tb.x_end, f),
        jnp.asarray(rest.state.qpos, f), jnp.asarray(rest.state.qvel, f), step_keys,
        jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(config.seed + 7919), i))(jnp.arange(N)))
    code = np.asarray(code)
    outcome = np.array([_CODES.get(int(c), "budget") for c in code])
    steps = np.asarray(active).sum(1).astype(np.int32)
    all_poses = np.concatenate([rest.pose[:, None], np.asarray(poses, np.float64)], 1)
    return EpisodeResults(policy.name, outcome, steps, all_poses, np.asarray(actions, np.int32))


def _float():
    import jax.numpy as jnp

    return jnp.zeros(()).dtype
