"""System identification: fit robot and physics parameters to robot logs by gradients through MJX.

The model: each logged atomic action is replayed in MJX from its logged start pose (the
chassis put there, wheels braked for `SysidConfig.settle_time`, then the action as the
backends run it: drive_time of driving, settle_time of braking). The loss is the mean
squared difference between predicted and logged end poses (x, y, z, roll, pitch, yaw;
and intermediate poses where the log has them), each divided by its sensor's noise
(`SensorParams`), so it is a negative log-likelihood up to scale: 1 per component when
the model is right and only the sensor noise is left (2 for positions, since the start
reading is noisy too). Squares up to `SysidConfig.huber` noise units, linear beyond
(Huber's loss, `robust_loss`): on stepfields a few logged actions whose contacts went
another way in the model (a wheel over a post's edge) have residuals of 30-60 sigma and
would otherwise set the fit (docs/sysid.md).

Parameters (`PARAMETERS`) enter the compiled MJX model as traced fields, substituted
with ``Model.replace`` before the steps (`substitute`): friction -> ``geom_friction`` of
the colliders; motor_torque -> the velocity servos' gain ``actuator_gainprm`` /
``actuator_biasprm`` (kv = torque / max wheel speed); chassis_mass -> ``body_mass``,
``body_inertia`` and ``body_invweight0`` of the chassis (scaled; the pole's share is
scaled with it, a small approximation measured in tests/emu_mjx/test_sysid.py);
wheel_radius -> the wheel spheres' ``geom_size``, ``geom_rbound`` and the wheels'
``body_inertia``. Bounds are kept by a transform: a fitted value is
``lo + (hi - lo) * sigmoid(z)`` and the optimiser moves z.

Gradients: MJX's constraint solver is a ``jax.lax.while_loop``, which reverse mode cannot
differentiate (and one solver iteration, the loop-free case, changes the physics far
beyond the effects fitted here). So the rollout's derivative is taken in forward mode,
one JVP per fitted parameter (a handful), and handed to ``jax.grad`` through a
``jax.custom_vjp``: ``jax.grad`` of any loss of the predictions works, at the cost of
1 + P tangent rollouts. The gradient is checked against central finite differences
(`finite_difference_check`).

Optimisers: optax Adam on z (`fit_gradient`) and, derivative-free, a cross-entropy
method on the same z and loss (`fit_cem`), with rollouts and wall time counted alike.
`identifiability` gives the Gauss-Newton (Fisher) standard error of each parameter from
the logs, and the weakest parameter combination.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import math
import threading
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from emu_mjx.compiled import CompiledCache
from emu_mjx.mjx_collision import require_pinned_mjx, traced_physics
from emu_mjx.robot import ATOMIC_ACTIONS, RobotParams
from emu_mjx.robot_logs import RobotLog, pose6_from_qpos, qpos_from_pose6
from emu_mjx.scene import (
    PhysicsParams,
    collider_centres,
    collider_ids,
    collider_offsets,
    window_half_width,
    window_positions,
    windowed_scene_xml,
)
from emu_mjx.sensors import pose_sigmas
from emu_mjx.sim import TerrainBatch
from emu_mjx.terrain import build_terrain

__all__ = ["PARAMETERS", "SysidConfig", "LogBatch", "DifferentiableRollout", "FitResult", "log_batch",
           "fit_gradient", "fit_levenberg_marquardt", "fit_cem", "fit_and_compare", "robust_loss", "finite_difference_check",
           "identifiability", "parameter_combination", "fits_spread", "fitted_physics", "timestep_study", "choose_timestep",
           "calibrated_robot", "pose_sigmas", "tangent_scales", "clipped_value_and_grad",
           "step_value_and_grad"]

# Fitted parameters: RobotParams field -> default bounds as factors of the nominal value.
PARAMETERS = {"friction": (0.4, 2.0), "motor_torque": (0.4, 2.0), "chassis_mass": (0.5, 2.0),
              "wheel_radius": (0.8, 1.2)}


@dataclasses.dataclass(frozen=True)
class SysidConfig:
    """Static settings of a fit.

    Attributes:
      params: RobotParams fields to fit (keys of `PARAMETERS`).
      bounds: (lo, hi) per param in its units; None: `PARAMETERS` factors x nominal.
      steps: Adam steps (`fit_gradient`) or CEM iterations (`fit_cem`).
      learning_rate: Adam's step size in the transformed space z.
      batch: logged actions per step (0: all; else a random subset each step).
      settle_time: braked seconds from the logged start pose before the action (s).
      sigma: noise of x, y, z (m), roll, pitch, yaw (rad); default `pose_sigmas()`.
      huber: the loss's Huber threshold in noise units (`robust_loss`): residuals beyond it
        count linearly, so the few logged actions whose contacts went another way in the
        model (a wheel over a post edge) do not set the fit; 0: plain squares.
      tangent_clip: the derivative fits' (Adam's and Levenberg-Marquardt's) cap on each logged
        action's tangent, in multiples of the median over the logs (`tangent_scales`): an action
        whose end pose sits next to a contact switch (a wheel on a post's edge) has a tangent
        hundreds of times the others', valid over a far smaller step, and would otherwise set
        the whole step (48 stepfield logs: one action held 96 % of the trace of J^T J).
        0: no cap (the exact derivative of the loss; `jax.grad`'s path).
      population, elite, cem_std: CEM population (simulated padded to `population_size`:
        a power of two of at least 8 wastes nothing), elite count and initial std in z.
      seed: minibatch and CEM draws.
    """

    params: tuple[str, ...] = ("friction", "motor_torque")
    bounds: tuple[tuple[float, float], ...] | None = None
    steps: int = 40
    learning_rate: float = 0.15
    batch: int = 0
    settle_time: float = 0.2
    sigma: tuple[float, ...] = pose_sigmas()
    huber: float = 3.0
    tangent_clip: float = 3.0
    population: int = 16
    elite: int = 4
    cem_std: float = 1.0
    seed: int = 0

    def __post_init__(self):
        unknown = [p for p in self.params if p not in PARAMETERS]
        if not self.params or unknown:
            raise ValueError(f"SysidConfig.params: expected some of {tuple(PARAMETERS)}, got {self.params!r}")
        if len(set(self.params)) != len(self.params):
            raise ValueError(f"SysidConfig.params: a parameter is named twice in {self.params!r}")
        if self.bounds is not None and (len(self.bounds) != len(self.params)
                                        or not all(0 < lo < hi for lo, hi in self.bounds)):
            raise ValueError(f"SysidConfig.bounds: expected one (lo, hi) with 0 < lo < hi per param, got {self.bounds!r}")
        if len(self.sigma) != 6 or not all(s > 0 for s in self.sigma):
            raise ValueError(f"SysidConfig.sigma: expected 6 noise levels > 0, got {self.sigma!r}")
        if self.steps < 1 or self.batch < 0 or not self.learning_rate > 0 or self.settle_time < 0 or self.huber < 0 \
                or not self.tangent_clip >= 0:
            raise ValueError("SysidConfig: expected steps >= 1, batch >= 0, learning_rate > 0, settle_time >= 0 s, "
                             "huber >= 0, tangent_clip >= 0")
        if not 1 <= self.elite < self.population:
            raise ValueError(f"SysidConfig.elite: expected 1 <= elite < population ({self.population}), got {self.elite}")

    def bounds_for(self, robot: RobotParams) -> np.ndarray:
        """(P, 2) bounds in the parameters' units."""
        if self.bounds is not None:
            return np.asarray(self.bounds, np.float64)
        return np.array([[getattr(robot, p) * f for f in PARAMETERS[p]] for p in self.params])


class LogBatch(NamedTuple):
    """Logged actions as MJX inputs (a pytree; B rows).

    terrain_index (B,) int32; qpos0 (B, 11) start state; targets (B, 2) wheel speed
    commands (rad/s, before any scaling); end (B, 6) logged end pose; mid_step (B, K)
    int32 step of each intermediate pose after the action's start; mid (B, K, 6) logged
    intermediate poses; mid_mask (B, K, 6) 1 where measured; weight (B,) 1 per real row.
    """

    terrain_index: jax.Array
    qpos0: jax.Array
    targets: jax.Array
    end: jax.Array
    mid_step: jax.Array
    mid: jax.Array
    mid_mask: jax.Array
    weight: jax.Array


def log_batch(log: RobotLog, robot: RobotParams, physics: PhysicsParams, rows=None) -> LogBatch:
    """The rows of `log` (all, or `rows`) as a `LogBatch`; the start pose gets a 5 mm lift."""
    if rows is not None:
        log = log.take(rows)
    f = jnp.zeros(()).dtype
    start = np.array(log.start)
    start[:, 2] += 0.005
    qpos0 = np.zeros((len(log), 11))
    qpos0[:, :7] = qpos_from_pose6(start)
    speeds = np.array([(a.left, a.right) for a in ATOMIC_ACTIONS]) * robot.max_wheel_speed
    steps = np.clip(np.round(np.nan_to_num(log.mid_t, nan=0.0) / physics.timestep).astype(np.int32) - 1, 0,
                    physics.action_steps - 1)
    mid_mask = np.isfinite(log.mid_pose) & np.isfinite(log.mid_t)[..., None]
    return LogBatch(jnp.asarray(log.terrain_id, jnp.int32), jnp.asarray(qpos0, f), jnp.asarray(speeds[log.action], f),
                    jnp.asarray(log.end, f), jnp.asarray(steps, jnp.int32), jnp.asarray(np.nan_to_num(log.mid_pose), f),
                    jnp.asarray(mid_mask, f), jnp.ones(len(log), f))


class _Ids(NamedTuple):
    colliders: np.ndarray
    wheels: np.ndarray  # geom ids of the wheel spheres
    wheel_bodies: np.ndarray
    chassis: int


def substitute(m, robot: RobotParams, ids: _Ids, names, theta):
    """The MJX model `m` (compiled for `robot`) with fitted values `theta` (P,) of `names`."""
    for name, v in zip(names, theta):
        if name == "friction":
            m = m.replace(geom_friction=m.geom_friction.at[ids.colliders, 0].set(v))
        elif name == "motor_torque":
            kv = v / robot.max_wheel_speed
            m = m.replace(actuator_gainprm=m.actuator_gainprm.at[:, 0].set(kv),
                          actuator_biasprm=m.actuator_biasprm.at[:, 2].set(-kv))
        elif name == "chassis_mass":
            c = ids.chassis
            s = (m.body_mass[c] + v - robot.chassis_mass) / m.body_mass[c]
            m = m.replace(body_mass=m.body_mass.at[c].set(m.body_mass[c] * s),
                          body_inertia=m.body_inertia.at[c].set(m.body_inertia[c] * s),
                          body_invweight0=m.body_invweight0.at[c].set(m.body_invweight0[c] / s))
        elif name == "wheel_radius":
            s = v / robot.wheel_radius
            m = m.replace(geom_size=m.geom_size.at[ids.wheels, 0].set(v),
                          geom_rbound=m.geom_rbound.at[ids.wheels].set(v),
                          body_inertia=m.body_inertia.at[ids.wheel_bodies].set(m.body_inertia[ids.wheel_bodies] * s * s))
        else:
            raise ValueError(f"params: unknown parameter {name!r}; expected one of {tuple(PARAMETERS)}")
    return m


def _cholesky_upper(a):
    """U with a = U^T U for symmetric positive definite a (..., n, n), in plain jnp ops."""
    n = a.shape[-1]
    L = jnp.zeros_like(a)
    for j in range(n):  # n is the robot's dof count (10): unrolled
        d = jnp.sqrt(a[..., j, j] - jnp.sum(L[..., j, :j] ** 2, -1))
        col = (a[..., j + 1:, j] - jnp.einsum("...ik,...k->...i", L[..., j + 1:, :j], L[..., j, :j])) / d[..., None]
        L = L.at[..., j, j].set(d).at[..., j + 1:, j].set(col)
    return jnp.swapaxes(L, -1, -2)


def _cho_solve_upper(c_and_lower, b):
    """x with (U^T U) x = b, U from `_cholesky_upper`; b (..., n) or (..., n, k)."""
    U, lower = c_and_lower
    if lower:
        raise NotImplementedError("lower Cholesky factors: MJX asks for upper ones")
    vec = b.ndim == U.ndim - 1
    x = b[..., None] if vec else b
    x = _triangular_solves(U, x)
    return x[..., 0] if vec else x


def _triangular_solves(U, b):
    """Solve U^T y = b forward, then U x = y backward, in plain jnp ops (b (..., n, k))."""
    n = U.shape[-1]
    y = jnp.zeros_like(b)
    for i in range(n):
        y = y.at[..., i, :].set((b[..., i, :] - jnp.einsum("...k,...kj->...j", U[..., :i, i], y[..., :i, :]))
                                / U[..., i, i][..., None])
    x = jnp.zeros_like(b)
    for i in reversed(range(n)):
        x = x.at[..., i, :].set((y[..., i, :] - jnp.einsum("...k,...kj->...j", U[..., i, i + 1:], x[..., i + 1:, :]))
                                / U[..., i, i][..., None])
    return x


@contextlib.contextmanager
def lapack_free_cholesky():
    """While open (CPU only), ``jax.scipy.linalg.cho_factor``/``cho_solve`` traced in this
    thread are plain jnp ops: jaxlib 0.10's batched LAPACK kernels can deadlock the CPU
    thread pool (docs/sysid.md, "A CPU hang"). Other threads and backends are untouched."""
    import jax.scipy.linalg as jsl

    if jax.default_backend() != "cpu":
        yield
        return
    owner, orig = threading.get_ident(), (jsl.cho_factor, jsl.cho_solve)
    mine = (lambda a, lower=False, **_: (_cholesky_upper(a), False) if not lower else orig[0](a, lower=True),
            _cho_solve_upper)

    def pick(k):
        return lambda *a, **kw: (mine[k] if threading.get_ident() == owner else orig[k])(*a, **kw)

    with _CHOLESKY_LOCK:
        jsl.cho_factor, jsl.cho_solve = pick(0), pick(1)
        try:
            yield
        finally:
            jsl.cho_factor, jsl.cho_solve = orig


_CHOLESKY_LOCK = threading.RLock()


def _wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def _forward_mode(f: Callable):
    """f(theta (P,), batch) -> array, differentiable by ``jax.grad``: its derivative is
    taken with one JVP per parameter (reverse mode cannot pass MJX's solver loop)."""

    @jax.custom_vjp
    def g(theta, batch):
        return f(theta, batch)

    def fwd(theta, batch):
        eye = jnp.eye(theta.shape[0], dtype=theta.dtype)
        y, jac = jax.vmap(lambda t: jax.jvp(lambda th: f(th, batch), (theta,), (t,)), out_axes=(None, -1))(eye)
        return y, jac

    def bwd(jac, ct):
        return jnp.tensordot(ct, jac, axes=ct.ndim), None

    g.defvjp(fwd, bwd)
    return g


class DifferentiableRollout:
    """Logged actions replayed in MJX as a function of fitted parameters.

    Args:
      terrains: the logs' terrains (`TerrainSpec`s or `Terrain`s), one block width.
      robot, physics: the nominal model (the fit starts from it; static).
      config: the fit's settings (which params, noise, settle time).
    """

    def __init__(self, terrains, robot: RobotParams, physics: PhysicsParams, config: SysidConfig):
        require_pinned_mjx()
        built = [build_terrain(t) if not hasattr(t, "blocks") else t for t in terrains]
        self.terrains = TerrainBatch.from_terrains(built)
        self.robot, self.physics, self.config = robot, physics, config
        bw = self.terrains.block_width
        self.mj_model = mujoco.MjModel.from_xml_string(windowed_scene_xml(robot, physics, bw))
        self.model = mjx.put_model(self.mj_model)
        cids = collider_ids(self.mj_model, robot)
        wheels = cids[:4]
        self._ids = _Ids(cids, wheels, self.mj_model.geom_bodyid[wheels],
                         mujoco.mj_name2id(self.mj_model, mujoco.mjtObj.mjOBJ_BODY, "chassis"))
        self._offsets = jnp.asarray(collider_offsets(self.mj_model, cids))
        self._half_widths = tuple(window_half_width(r, bw) for r in robot.collider_radii)
        f = jnp.zeros(()).dtype
        self._blocks, self._origins = jnp.asarray(self.terrains.blocks, f), jnp.asarray(self.terrains.origins, f)
        self._sigma = jnp.asarray(config.sigma, f)
        self._fns = CompiledCache(max_size=4)
        self.nominal = np.array([getattr(robot, p) for p in config.params])
        self.bounds = config.bounds_for(robot)

    def with_config(self, config: SysidConfig) -> "DifferentiableRollout":
        """The same rollout (model, terrains, compiled programs) under other optimiser
        settings (steps, learning rate, batch, CEM population); the fitted params, their
        bounds, the noise and the settle time must stay those of this rollout's config."""
        same = ("params", "bounds", "sigma", "settle_time")
        if any(getattr(config, k) != getattr(self.config, k) for k in same):
            raise ValueError(f"with_config: {', '.join(same)} must equal this rollout's; build a new "
                             "DifferentiableRollout for other ones")
        other = copy.copy(self)  # shares the model, terrains and compiled programs
        other.config = config
        return other

    def _one(self, m, blocks, origin, qpos0, targets, mid_step):
        """(K + 1, 6) poses of one robot at its intermediate steps and at the end."""
        n_settle = int(round(self.config.settle_time / self.physics.timestep))
        n_drive, n_steps = self.physics.drive_steps, self.physics.action_steps
        bw, offsets, hw = self.terrains.block_width, self._offsets, self._half_widths
        drive = jnp.stack([targets[0], targets[1], targets[0], targets[1]])

        def step(d, t):
            mocap = window_positions(collider_centres(d.qpos, offsets, jnp), blocks, origin, bw, hw, jnp)
            ctrl = jnp.where((t >= n_settle) & (t < n_settle + n_drive), drive, 0.0)
            d = mjx.step(m, d.replace(mocap_pos=mocap, ctrl=ctrl))
            return d, pose6_from_qpos(d.qpos, jnp)

        d = mjx.make_data(m).replace(qpos=qpos0)
        d, poses = jax.lax.scan(step, d, jnp.arange(n_settle + n_steps))
        return jnp.concatenate([poses[n_settle + mid_step], poses[-1:]], 0)

    def predict(self, theta, batch: LogBatch):
        """(B, K + 1, 6) predicted intermediate and end poses at parameters theta (P,)."""
        with traced_physics(), lapack_free_cholesky():  # the exact sphere-box contact while traced
            m = substitute(self.model, self.robot, self._ids, self.config.params, theta)
            one = lambda k, q, tg, ms: self._one(m, self._blocks[k], self._origins[k], q, tg, ms)  # noqa: E731
            return jax.vmap(one)(batch.terrain_index, batch.qpos0, batch.targets, batch.mid_step)

    def residuals(self, predicted, batch: LogBatch):
        """(B, K + 1, 6) noise-normalised differences, 0 where nothing was measured."""
        logged = jnp.concatenate([batch.mid, batch.end[:, None]], 1)
        mask = measured_mask(batch)
        diff = predicted - logged
        diff = jnp.concatenate([diff[..., :3], _wrap(diff[..., 3:])], -1)
        return diff / self._sigma * mask, mask

    def loss(self, theta, batch: LogBatch):
        """Mean robust loss of the normalised residuals (a scalar, `robust_loss`); ``jax.grad`` works on it."""
        r, mask = self.residuals(_forward_mode(self.predict)(theta, batch), batch)
        return robust_loss(r, mask, self.config.huber, jnp)

    def value_and_grad(self, theta, batch: LogBatch):
        """(loss, d loss / d theta (P,)), one compiled program per batch shape."""
        fn = self._fns.get("value_and_grad", lambda _: jax.jit(jax.value_and_grad(self.loss)))
        return fn(jnp.asarray(theta, self._sigma.dtype), batch)

    def population_loss(self, thetas, batch: LogBatch):
        """(S,) losses of S parameter vectors thetas (S, P), forward only.

        The population is padded (with its first row) to `population_size(S)`, so a fit's
        single final evaluation, Levenberg-Marquardt's candidates and a small study share
        one compiled program per batch shape."""
        thetas = np.asarray(thetas, np.float64)
        if thetas.ndim != 2 or len(thetas) < 1:
            raise ValueError(f"population_loss: expected thetas (S >= 1, P), got shape {thetas.shape}")
        n = len(thetas)
        padded = np.concatenate([thetas, np.repeat(thetas[:1], population_size(n) - n, 0)])
        fn = self._fns.get("population", lambda _: jax.jit(
            lambda th, b: jax.vmap(lambda t: _plain_loss(self, t, b))(th)))
        return fn(jnp.asarray(padded, self._sigma.dtype), batch)[:n]

    def jacobian(self, theta, batch: LogBatch):
        """(residuals (B, K+1, 6), d residuals / d log theta (B, K+1, 6, P)), forward mode."""
        def both(theta, batch):
            def res_log(u):  # of the traced batch: the compiled program serves every batch of its shape
                return self.residuals(self.predict(jnp.exp(u), batch), batch)[0]

            u = jnp.log(theta)
            eye = jnp.eye(u.shape[0], dtype=u.dtype)
            return jax.vmap(lambda t: jax.jvp(res_log, (u,), (t,)), out_axes=(None, -1))(eye)

        fn = self._fns.get("jacobian", lambda _: jax.jit(both))
        return fn(jnp.asarray(theta, self._sigma.dtype), batch)

    # the bounded transform: theta = lo + (hi - lo) * sigmoid(z)
    def to_theta(self, z):
        lo, hi = jnp.asarray(self.bounds[:, 0]), jnp.asarray(self.bounds[:, 1])
        return lo + (hi - lo) * jax.nn.sigmoid(z)

    def to_z(self, theta):
        lo, hi = self.bounds[:, 0], self.bounds[:, 1]
        u = np.clip((np.asarray(theta, np.float64) - lo) / (hi - lo), 1e-6, 1 - 1e-6)
        return np.log(u / (1 - u))


def population_size(n: int) -> int:
    """The compiled population size for n parameter vectors: 8, or the next power of two."""
    return max(8, 1 << (int(n) - 1).bit_length())


def measured_mask(batch: LogBatch):
    """(B, K + 1, 6) 1 where a pose component was logged (every end pose; the intermediate
    poses the log has), times the row's weight."""
    return jnp.concatenate([batch.mid_mask, jnp.ones_like(batch.end[:, None])], 1) * batch.weight[:, None, None]


def robust_loss(r, mask, huber: float, xp=np):
    """Mean over the measured components of Huber's rho of the normalised residuals r
    (any shape; mask 1 where measured): r^2 inside ``huber``, 2 huber |r| - huber^2 beyond
    (plain squares with huber = 0). So it is 1 per component where the model is right."""
    return xp.sum(_rho(r, huber, xp)) / xp.maximum(xp.sum(mask), 1.0)


def _rho(r, huber: float, xp):
    a = xp.abs(r)
    return r * r if huber <= 0 else xp.where(a <= huber, r * r, 2.0 * huber * a - huber * huber)


def huber_weights(r, huber: float):
    """Iteratively reweighted least squares weights of Huber's rho: 1 inside, huber/|r| beyond."""
    a = np.abs(r)
    return np.ones_like(r) if huber <= 0 else np.where(a <= huber, 1.0, huber / np.maximum(a, 1e-30))


def tangent_scales(jac, clip: float) -> np.ndarray:
    """(B,) factors that cap each logged action's tangent at ``clip`` times the median.

    jac: (B, ..., P) derivatives of each action's residuals (`DifferentiableRollout.jacobian`);
    an action's tangent norm is that of its whole block. Factor min(1, clip * median / norm),
    the median over the actions with a nonzero tangent; all ones with clip = 0."""
    jac = np.asarray(jac, np.float64)
    norms = np.sqrt(np.sum(jac.reshape(len(jac), -1) ** 2, 1))
    if clip <= 0 or not np.any(norms > 0):
        return np.ones(len(jac))
    cap = clip * float(np.median(norms[norms > 0]))
    return np.where(norms > cap, cap / np.maximum(norms, 1e-300), 1.0)


def _clipped_jacobian(rollout: DifferentiableRollout, theta, batch: LogBatch):
    """(r (B, K+1, 6), d r / d log theta (B, K+1, 6, P)) in float64, each action's tangent
    capped by `tangent_scales` at the rollout's ``tangent_clip``."""
    r, jac = rollout.jacobian(theta, batch)
    jac = np.asarray(jac, np.float64)
    return np.asarray(r, np.float64), jac * tangent_scales(jac, rollout.config.tangent_clip)[:, None, None, None]


def clipped_value_and_grad(rollout: DifferentiableRollout, theta, batch: LogBatch):
    """(loss, d loss / d theta (P,)) with each action's tangent capped (`tangent_scales`).

    The loss's derivative is the sum over actions of rho'(r) dr/dtheta over the measured count;
    with tangent_clip = 0 it equals ``rollout.value_and_grad``'s (`jax.grad`), with a cap the
    few actions next to a contact switch no longer set its direction. Same rollouts as
    ``value_and_grad``: the primal and one tangent per parameter."""
    theta = np.asarray(theta, np.float64)
    r, jac = _clipped_jacobian(rollout, theta, batch)
    mask = np.asarray(measured_mask(batch), np.float64)
    huber = rollout.config.huber
    drho = 2.0 * huber_weights(r, huber) * r  # Huber's rho'(r)
    g_log = np.einsum("bkcp,bkc->p", jac, drho) / max(float(mask.sum()), 1.0)
    return float(robust_loss(r, mask, huber)), g_log / theta


def step_value_and_grad(rollout: DifferentiableRollout, theta, batch: LogBatch):
    """(loss, gradient (P,)) as Adam steps by: `clipped_value_and_grad` at the rollout's
    ``tangent_clip``, or ``jax.grad``'s exact one (``rollout.value_and_grad``) with no cap."""
    if rollout.config.tangent_clip > 0:
        return clipped_value_and_grad(rollout, theta, batch)
    return rollout.value_and_grad(theta, batch)


def _plain_loss(rollout: DifferentiableRollout, theta, batch: LogBatch):
    r, mask = rollout.residuals(rollout.predict(theta, batch), batch)
    return robust_loss(r, mask, rollout.config.huber, jnp)


@dataclasses.dataclass(frozen=True)
class FitResult:
    """A fit's path. history: one dict per step (step, rollouts so far: logged actions
    simulated, each JVP tangent counted as one, wall_s, loss,
    theta); theta: (P,) the final values; loss: the final loss on all logs."""

    method: str
    params: tuple[str, ...]
    theta: np.ndarray
    loss: float
    history: list

    def to_dict(self) -> dict:
        return {"method": self.method, "params": list(self.params), "theta": self.theta.tolist(),
                "loss": self.loss, "history": self.history}


def _subsets(n: int, config: SysidConfig):
    rng = np.random.default_rng(np.random.SeedSequence([config.seed, 0x51D]))
    while True:
        yield None if not config.batch or config.batch >= n else np.sort(rng.choice(n, config.batch, replace=False))


def _say_step(progress: bool, method: str, h: dict, steps: int) -> None:
    if progress:
        print(f"[sysid] {method} {h['step'] + 1}/{steps}: loss {h['loss']:.4f}, {h['rollouts']:,} logged actions "
              f"simulated, {h['wall_s']:.0f} s", flush=True)


def fit_gradient(rollout: DifferentiableRollout, log: RobotLog, theta0=None, progress: bool = False) -> FitResult:
    """optax Adam on z (bounded transform) from theta0 (default: nominal), `steps` steps
    with a cosine-decaying step size; each step's gradient over `batch` logged actions
    (0: all), each action's tangent capped at ``tangent_clip`` times the median
    (`clipped_value_and_grad`; 0: ``jax.grad`` of the loss). With all logs in every step the
    result is the lowest-loss point of the path (the loss of each step is then over every
    log); with minibatches, the last point. ``progress`` prints a line per step."""
    import optax

    cfg = rollout.config
    full = log_batch(log, rollout.robot, rollout.physics)
    z = jnp.asarray(rollout.to_z(rollout.nominal if theta0 is None else theta0), full.end.dtype)
    # the step size decays (cosine, to 5 %): Adam's steps do not shrink with the gradient
    opt = optax.adam(optax.cosine_decay_schedule(cfg.learning_rate, cfg.steps, alpha=0.05))
    state = opt.init(z)
    history, t0, rollouts = [], time.perf_counter(), 0
    subsets, every_log = _subsets(len(log), cfg), True
    for step in range(cfg.steps):
        rows = next(subsets)
        every_log &= rows is None
        batch = full if rows is None else log_batch(log, rollout.robot, rollout.physics, rows)
        theta, pullback = jax.vjp(rollout.to_theta, z)
        loss, g_theta = step_value_and_grad(rollout, theta, batch)
        (g_z,) = pullback(jnp.asarray(g_theta, z.dtype))
        rollouts += (1 + len(theta)) * len(batch.weight)  # the primal and one tangent per parameter, as LM counts
        history.append({"step": step, "rollouts": rollouts, "wall_s": time.perf_counter() - t0, "loss": float(loss),
                        "theta": np.asarray(theta).tolist()})
        _say_step(progress, "Adam", history[-1], cfg.steps)
        updates, state = opt.update(g_z, state)
        z = optax.apply_updates(z, updates)
    theta = np.asarray(rollout.to_theta(z), np.float64)
    # the final loss over every log (the same measure as fit_cem's), by the program the steps compiled
    final = float(step_value_and_grad(rollout, theta, full)[0])
    history.append({"step": cfg.steps, "rollouts": rollouts + (1 + len(theta)) * len(full.weight),
                    "wall_s": time.perf_counter() - t0, "loss": final, "theta": theta.tolist()})
    if every_log:
        # every step's loss was over all logs: keep the lowest point of the path, as CEM keeps its best draw
        # (a rough loss lets Adam's fixed-size steps overshoot after a good first one)
        best = min((h for h in history if np.isfinite(h["loss"])), key=lambda h: h["loss"], default=history[-1])
        theta, final = np.asarray(best["theta"], np.float64), best["loss"]
    return FitResult("gradient (optax Adam)", cfg.params, theta, final, history)


def fit_cem(rollout: DifferentiableRollout, log: RobotLog, theta0=None, progress: bool = False) -> FitResult:
    """Cross-entropy method on z: `population` draws per iteration from a diagonal Gaussian,
    refit to the `elite` best; the best draw so far is the estimate. Forward rollouts only.
    ``progress`` prints a line per iteration."""
    cfg = rollout.config
    batch = log_batch(log, rollout.robot, rollout.physics)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0xCE3]))
    mean = rollout.to_z(rollout.nominal if theta0 is None else theta0)
    std = np.full(len(mean), cfg.cem_std)
    best_z, best = mean, math.inf
    history, t0, rollouts = [], time.perf_counter(), 0
    for it in range(cfg.steps):
        zs = mean + std * rng.standard_normal((cfg.population, len(mean)))
        zs[0] = best_z if math.isfinite(best) else mean  # keep the incumbent (elitism)
        thetas = np.asarray(rollout.to_theta(jnp.asarray(zs)))
        losses = np.asarray(rollout.population_loss(thetas, batch), np.float64)
        rollouts += population_size(cfg.population) * len(log)  # as simulated: a padded population's copies too
        order = np.argsort(np.where(np.isfinite(losses), losses, np.inf))
        if losses[order[0]] < best:
            best, best_z = float(losses[order[0]]), zs[order[0]]
        elite = zs[order[: cfg.elite]]
        mean, std = elite.mean(0), np.maximum(elite.std(0), 1e-3)
        history.append({"step": it, "rollouts": rollouts, "wall_s": time.perf_counter() - t0, "loss": best,
                        "theta": np.asarray(rollout.to_theta(jnp.asarray(best_z))).tolist()})
        _say_step(progress, "CEM", history[-1], cfg.steps)
    theta = np.asarray(rollout.to_theta(jnp.asarray(best_z)), np.float64)
    return FitResult("cross-entropy method", cfg.params, theta, best, history)


def fit_levenberg_marquardt(rollout: DifferentiableRollout, log: RobotLog, theta0=None,
                            progress: bool = False) -> FitResult:
    """Levenberg-Marquardt on log theta, `steps` iterations, derivatives by forward mode.

    Each iteration takes the residuals and their Jacobian over every log (`jacobian`:
    1 + P tangent rollouts per log; each action's row capped at ``tangent_clip`` times the
    median, `tangent_scales`), weights them for Huber's loss (`huber_weights`, as
    iteratively reweighted least squares), solves the damped Gauss-Newton system for a ladder of
    eight damping factors at once, and evaluates every candidate in one forward population call
    (`population_loss`); the best candidate is kept only if it lowers the loss (else the
    damping grows). So, unlike Adam's steps on a loss as rough as contact makes it, the loss
    never rises. Values are clipped to the bounds.
    """
    cfg = rollout.config
    batch = log_batch(log, rollout.robot, rollout.physics)
    lo, hi = np.log(rollout.bounds[:, 0]), np.log(rollout.bounds[:, 1])
    theta = np.asarray(rollout.nominal if theta0 is None else theta0, np.float64)
    # lambda, times diag(J^T J) (Marquardt's scaling): 8 candidates, the compiled population's size
    ladder = np.array([1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0])
    mask = np.asarray(measured_mask(batch))
    scale, best = 1.0, math.inf
    history, t0, rollouts, P = [], time.perf_counter(), 0, len(theta)
    r = J = None
    for it in range(cfg.steps):
        if J is None:  # after a rejected step theta is unchanged: its Jacobian still holds
            r, jac = _clipped_jacobian(rollout, theta, batch)
            r, J = r.reshape(-1), jac.reshape(-1, P)
            rollouts += (1 + P) * len(log)
        if not math.isfinite(best):
            best = float(robust_loss(r, mask, cfg.huber))
            history.append({"step": -1, "rollouts": rollouts, "wall_s": time.perf_counter() - t0, "loss": best,
                            "theta": theta.tolist()})
        w = huber_weights(r, cfg.huber)  # Huber's rho by reweighted least squares
        A, g = J.T @ (w[:, None] * J), J.T @ (w * r)
        D = np.diag(np.maximum(np.diag(A), 1e-9 * max(float(np.max(np.diag(A))), 1e-30)))
        steps = [np.linalg.solve(A + scale * lam * D, -g) for lam in ladder]
        cands = np.exp(np.clip(np.log(theta)[None] + np.array(steps), lo, hi))
        losses = np.asarray(rollout.population_loss(cands, batch), np.float64)
        rollouts += population_size(len(cands)) * len(log)
        k = int(np.nanargmin(np.where(np.isfinite(losses), losses, np.inf)))
        if losses[k] < best:
            theta, best, J = cands[k], float(losses[k]), None
            scale = max(scale * 0.3, 1e-3) if k == 0 else scale
        else:
            scale *= 10.0
        history.append({"step": it, "rollouts": rollouts, "wall_s": time.perf_counter() - t0, "loss": best,
                        "theta": theta.tolist()})
        _say_step(progress, "LM", history[-1], cfg.steps)
    return FitResult("gradient (Levenberg-Marquardt)", cfg.params, theta, best, history)


def fit_and_compare(rollout: DifferentiableRollout, log: RobotLog, lm_steps: int = 0, cem_steps: int = 0,
                    progress: bool = False) -> tuple[list[FitResult], FitResult]:
    """(fits, the one with the lowest final loss over every log): optax Adam
    (`fit_gradient`, the rollout's `steps`), then, where their step counts are > 0,
    Levenberg-Marquardt and the cross-entropy method on the same logs and loss."""
    if lm_steps < 0 or cem_steps < 0:
        raise ValueError(f"fit_and_compare: lm_steps, cem_steps: expected >= 0, got {lm_steps}, {cem_steps}")
    fits = [fit_gradient(rollout, log, progress=progress)]
    for steps, fit in ((lm_steps, fit_levenberg_marquardt), (cem_steps, fit_cem)):
        if steps:
            fits.append(fit(rollout.with_config(dataclasses.replace(rollout.config, steps=steps)), log, progress=progress))
    return fits, min(fits, key=lambda f: f.loss if np.isfinite(f.loss) else np.inf)


def finite_difference_check(rollout: DifferentiableRollout, batch: LogBatch, theta, rel_step: float = 0.02) -> list:
    """Per parameter: the ``jax.grad`` derivative of the loss and the central finite
    difference with step ``rel_step * theta`` (both through the one compiled program)."""
    theta = np.asarray(theta, np.float64)
    _, g = rollout.value_and_grad(theta, batch)
    rows = []
    for i, name in enumerate(rollout.config.params):
        h = rel_step * theta[i]
        up, dn = theta.copy(), theta.copy()
        up[i] += h
        dn[i] -= h
        fd = (float(rollout.value_and_grad(up, batch)[0]) - float(rollout.value_and_grad(dn, batch)[0])) / (2 * h)
        grad = float(np.asarray(g)[i])
        rows.append({"param": name, "grad": grad, "fd": fd, "step": h,
                     "rel_error": abs(grad - fd) / max(abs(fd), 1e-12)})
    return rows


def identifiability(rollout: DifferentiableRollout, log: RobotLog, theta) -> dict:
    """Gauss-Newton (Fisher) analysis of the logs at theta: the relative standard error of
    each parameter (1 sigma, fraction of its value), and every parameter direction (unit
    vectors in log-parameter space, weakest first) with its standard error and its name as
    a product of powers (`parameter_combination`). The noise alone sets these errors; a
    model that differs from the robot can move a fit much further along a weak direction
    (`fits_spread` measures that from the fits)."""
    batch = log_batch(log, rollout.robot, rollout.physics)
    _, jac = rollout.jacobian(np.asarray(theta, np.float64), batch)
    params = list(rollout.config.params)
    J = np.asarray(jac, np.float64).reshape(-1, len(params))
    F = J.T @ J
    w, V = np.linalg.eigh(F)
    V = V * np.sign(V[np.argmax(np.abs(V), 0), np.arange(len(w))])  # largest component positive
    cov = np.linalg.pinv(F)
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    directions = [{"direction": V[:, i].tolist(), "se": float(1 / math.sqrt(max(w[i], 1e-30))),
                   "name": parameter_combination(params, V[:, i])} for i in range(len(w))]
    return {"params": params, "relative_se": se.tolist(), "weakest_direction": V[:, 0].tolist(),
            "weakest_se": directions[0]["se"], "fisher_eigenvalues": w.tolist(), "directions": directions}


def parameter_combination(params, direction, floor: float = 0.2) -> str:
    """A log-parameter direction as the product of powers it measures, the largest power 1
    and components below ``floor`` of it left out: (0.71, 0.70) on motor torque and chassis
    mass is "motor_torque * chassis_mass^0.98", (0.70, -0.71) "chassis_mass / motor_torque^0.98"."""
    d = np.asarray(direction, np.float64)
    d = d / d[np.argmax(np.abs(d))]
    up = [(p, c) for p, c in zip(params, d) if c >= floor]
    down = [(p, -c) for p, c in zip(params, d) if c <= -floor]

    def term(p, c):
        return p if abs(c - 1) < 0.005 else f"{p}^{c:.2f}"

    text = " * ".join(term(p, c) for p, c in up)
    return text + "".join(f" / {term(p, c)}" for p, c in down)


def fits_spread(ident: dict, thetas) -> list[float]:
    """Per direction of `identifiability` (weakest first): how far apart the fits thetas
    (K, P) lie along it, max - min of the direction times log theta (so 0.05 is about 5 %).
    Fits of the same logs by different optimisers that end far apart along a direction
    have not pinned it: the loss is flat there, whatever the Fisher error says."""
    u = np.log(np.asarray(thetas, np.float64))
    if u.ndim != 2 or len(u) < 2:
        raise ValueError(f"fits_spread: expected two or more fits (K >= 2, P), got shape {u.shape}")
    along = u @ np.array([d["direction"] for d in ident["directions"]]).T  # (K, P)
    return (along.max(0) - along.min(0)).tolist()


def fitted_physics(timestep: float, iterations: int = 0, physics: PhysicsParams = PhysicsParams()) -> PhysicsParams:
    """`physics` at another time step (s) for the fitted simulator, with `iterations` solver
    iterations (0: `physics`' iterations scaled with its time step / `timestep`, so 8 at
    0.005 s from the nominal 4 at 0.01 s) and a line search of 1.5 times that (at least
    `physics`' own). A coarse step's discretisation error is a model error the fit absorbs
    into the parameters (docs/sysid.md)."""
    if not timestep > 0 or iterations < 0:
        raise ValueError(f"fitted_physics: expected timestep > 0 s and iterations >= 0, got {timestep}, {iterations}")
    it = int(iterations) or max(1, round(physics.iterations * physics.timestep / timestep))
    return dataclasses.replace(physics, timestep=float(timestep), iterations=it,
                               ls_iterations=max(physics.ls_iterations, 3 * it // 2))


def timestep_study(log: RobotLog, robot: RobotParams, physics: PhysicsParams, config: SysidConfig, timesteps,
                   theta=None, iterations: int = 0) -> tuple[list[dict], list[DifferentiableRollout]]:
    """(rows, rollouts), per time step (s, coarsest first): the loss over every log at the
    nominal parameters (what a user can compute) and, with ``theta`` (P,), at theta too (a
    proxy's hidden truth), with the fitted simulator at that step (`fitted_physics` with
    `iterations`); and that step's rollout, whose compiled programs a fit at the chosen step
    can go on with. One compile each."""
    steps = [float(t) for t in timesteps]
    if not steps or any(b >= a for a, b in zip(steps, steps[1:])):
        raise ValueError(f"timestep_study: expected time steps from coarsest to finest, got {steps}")
    rows, rollouts = [], []
    for dt in steps:
        ro = DifferentiableRollout(log.terrains, robot, fitted_physics(dt, iterations, physics), config)
        thetas = np.stack([ro.nominal] + ([np.asarray(theta, np.float64)] if theta is not None else []))
        losses = np.asarray(ro.population_loss(thetas, log_batch(log, ro.robot, ro.physics)), np.float64)
        rows.append({"timestep": dt, "iterations": ro.physics.iterations, "loss_nominal": float(losses[0])}
                    | ({"loss_theta": float(losses[1])} if theta is not None else {}))
        rollouts.append(ro)
    return rows, rollouts


def choose_timestep(rows, rel_tol: float = 0.01) -> float:
    """The coarsest step of a `timestep_study` (coarsest first) after which refining no longer
    lowers the loss at the nominal model by ``rel_tol`` or more: there the simulator's own
    discretisation error has fallen below what the logs can see."""
    if not rows:
        raise ValueError("choose_timestep: expected a non-empty timestep_study")
    for a, b in zip(rows, rows[1:]):
        if b["loss_nominal"] > a["loss_nominal"] * (1 - rel_tol):
            return a["timestep"]
    return rows[-1]["timestep"]


def calibrated_robot(robot: RobotParams, params, theta) -> RobotParams:
    """`robot` with the fitted values theta of `params` (RobotParams fields)."""
    return dataclasses.replace(robot, **{p: float(v) for p, v in zip(params, theta)})
