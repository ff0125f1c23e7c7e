"""System identification through MJX (emu_mjx.sysid) against the reality proxy's hidden truth.

Three compiled programs for the module, each one a claim needs (the Jacobian of Adam, LM,
identifiability and the clock check; `jax.grad`'s value-and-gradient of the finite-difference
check; LM's forward population), all on one batch shape: flat ground, the paper's 1 s actions
with 0.3 s of braking, 8 logged straight drives (4 robots, 2 each) with the sensors' noise on
every logged pose and the tracker's intermediate poses every 0.2 s (6 per drive), one hidden
parameter (the wheel radius). The clock test's noise-free drives have the same shape, so
they replay in the fits' Jacobian program. (16 end-pose-only drives gave the same claims;
measured with these 8: see docs/decisions.md, issue 37.)
Spins are left out here: their sideways drift jumps with the parameters (docs/sysid.md).
"""

import dataclasses

import numpy as np
import pytest

from emu_mjx import PhysicsParams, RobotParams, flat_spec
from emu_mjx.reality import drive_logs, hidden_reality
from emu_mjx.sysid import (
    DifferentiableRollout,
    SysidConfig,
    clipped_value_and_grad,
    finite_difference_check,
    fit_gradient,
    fit_levenberg_marquardt,
    log_batch,
    measured_mask,
    substitute,
    tangent_scales,
)

PHYSICS = PhysicsParams(settle_time=0.3, friction_jitter=0.0, motor_gain_jitter=0.0)
TRUE_RADIUS = 0.070  # m; the nominal model says 0.075
STRAIGHT = (0, 1, 0, 0, 0, 0, 1, 0)  # forward and backward


@pytest.fixture(scope="module")
def proxy():
    hidden = hidden_reality(0, physics=PHYSICS, perturb=(), unmodelled=False)
    return dataclasses.replace(hidden, robot=dataclasses.replace(RobotParams(), wheel_radius=TRUE_RADIUS))


MID_INTERVAL = 0.2  # s: 6 tracker readings before each 1.3 s action's end


@pytest.fixture(scope="module")
def logs(proxy):
    return drive_logs(proxy, [flat_spec()] * 4, 8, seed=1, probabilities=STRAIGHT, mid_interval=MID_INTERVAL)


@pytest.fixture(scope="module")
def rollout():
    cfg = SysidConfig(params=("wheel_radius",), steps=8, learning_rate=0.3)
    return DifferentiableRollout([flat_spec()], RobotParams(), PHYSICS, cfg)


def test_the_logs_are_labelled_a_proxy_and_hide_its_truth(logs):
    assert "NOT a real robot" in logs.source
    assert "wheel_radius" not in str(logs.extra)


def test_substituted_wheel_radius_is_the_compiled_one(rollout):
    """The traced substitution against MuJoCo's own compile of the changed robot."""
    import jax.numpy as jnp
    import mujoco

    from emu_mjx.scene import windowed_scene_xml

    changed = dataclasses.replace(RobotParams(), wheel_radius=TRUE_RADIUS)
    ref = mujoco.MjModel.from_xml_string(windowed_scene_xml(changed, PHYSICS, 0.1))
    m = substitute(rollout.model, rollout.robot, rollout._ids, ("wheel_radius",), jnp.array([TRUE_RADIUS]))
    w = rollout._ids.wheels
    np.testing.assert_allclose(np.asarray(m.geom_size)[w], ref.geom_size[w], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(m.body_inertia), ref.body_inertia, rtol=1e-5)


def test_gradient_fit_recovers_the_hidden_wheel_radius(rollout, logs):
    fit = fit_gradient(rollout, logs)
    assert abs(fit.theta[0] - TRUE_RADIUS) / TRUE_RADIUS < 0.05, fit.history
    assert abs(rollout.nominal[0] - TRUE_RADIUS) / TRUE_RADIUS > 0.05  # the fit had somewhere to go
    assert fit.loss < fit.history[0]["loss"]
    # every step saw all logs: the result is the path's lowest point, with its own theta
    best = min(fit.history, key=lambda h: h["loss"])
    assert fit.loss == best["loss"] and fit.theta.tolist() == best["theta"], fit.history
    # a step over every log simulates each once and once more per parameter (its JVP tangent), as LM counts
    assert [h["rollouts"] for h in fit.history[:2]] == [2 * len(logs), 4 * len(logs)]


def test_gradient_matches_central_finite_differences_on_straight_drives(rollout, logs):
    """Smooth case: the end poses of straight drives, wheel radius (distance = wheel speed x
    radius x time); tolerance 5 % of the derivative, central step 1 % of the radius. The
    intermediate readings are masked out (the fits' batch shape, so the same program): with
    them the loss is rougher at this step (measured: 8 % off at a 1 % step, 0.5 % at 0.3 %;
    docs/decisions.md, issue 37)."""
    import jax.numpy as jnp

    batch = log_batch(logs, rollout.robot, PHYSICS)
    batch = batch._replace(mid_mask=jnp.zeros_like(batch.mid_mask))
    (row,) = finite_difference_check(rollout, batch, np.array([0.073]), rel_step=0.01)
    assert abs(row["fd"]) > 100.0  # the loss does depend on the radius here (1/m)
    assert row["rel_error"] < 0.05, row


def test_the_uncapped_tangent_gradient_is_jax_grads(rollout, logs):
    """The Jacobian path Adam and LM use, with no cap, against ``jax.grad`` of the loss."""
    batch = log_batch(logs, rollout.robot, PHYSICS)
    theta = np.array([0.073])
    uncapped = rollout.with_config(dataclasses.replace(rollout.config, tangent_clip=0.0))
    loss, grad = clipped_value_and_grad(uncapped, theta, batch)
    ref_loss, ref_grad = rollout.value_and_grad(theta, batch)
    assert abs(float(ref_grad[0])) > 100.0
    np.testing.assert_allclose(loss, float(ref_loss), rtol=1e-4)  # float64 sums of float32 residuals
    np.testing.assert_allclose(grad, np.asarray(ref_grad, np.float64), rtol=1e-3)


def test_the_jacobian_program_replays_the_batch_it_is_given(rollout, logs):
    """One compiled Jacobian serves every batch of its shape: the logs in reverse order give
    the residuals in reverse order (it once replayed the first call's batch, held as constants)."""
    theta = np.array([0.073])
    r, jac = rollout.jacobian(theta, log_batch(logs, rollout.robot, PHYSICS))
    r_rev, jac_rev = rollout.jacobian(theta, log_batch(logs.take(np.arange(len(logs))[::-1]), rollout.robot, PHYSICS))
    r, jac, r_rev, jac_rev = (np.asarray(a) for a in (r, jac, r_rev, jac_rev))
    assert np.abs(r[0] - r[-1]).max() > 0.5  # the reversal is visible
    # float32 contact physics: a log's place in the batch moves its residuals by a few 1e-3 sigma
    np.testing.assert_allclose(r_rev, r[::-1], rtol=0, atol=0.02)
    np.testing.assert_allclose(jac_rev, jac[::-1], rtol=0, atol=0.02 * np.abs(jac).max())


def test_tangent_scales_cap_only_the_outlying_actions():
    rng = np.random.default_rng(0)
    jac = rng.normal(size=(9, 2, 6, 3))
    jac[4] *= 200.0  # an action next to a contact switch
    jac[7] = 0.0  # an unweighted action: no tangent, left out of the median
    norms = np.sqrt((jac.reshape(9, -1) ** 2).sum(1))
    s = tangent_scales(jac, 3.0)
    cap = 3.0 * np.median(norms[norms > 0])
    assert s[4] < 0.05 and np.isclose(s[4] * norms[4], cap)
    assert np.all(s[np.arange(9) != 4] == 1.0)
    assert np.all(tangent_scales(jac, 0.0) == 1.0)
    with pytest.raises(ValueError, match="tangent_clip"):
        SysidConfig(tangent_clip=-1.0)


def test_levenberg_marquardt_recovers_the_hidden_wheel_radius_and_never_raises_the_loss(rollout, logs):
    fit = fit_levenberg_marquardt(rollout.with_config(dataclasses.replace(rollout.config, steps=2)), logs)
    assert abs(fit.theta[0] - TRUE_RADIUS) / TRUE_RADIUS < 0.05, fit.history
    losses = [h["loss"] for h in fit.history]
    assert losses == sorted(losses, reverse=True) and losses[-1] < losses[0], losses
    # the accepted loss is the forward loss at the fitted value (the measure CEM reports)
    assert np.isclose(fit.loss, float(np.asarray(rollout.population_loss(fit.theta[None], log_batch(logs, rollout.robot,
                                                                                                    PHYSICS)))[0]),
                      rtol=1e-3)  # float32: a population of 5 and of 1 round differently


def test_logged_intermediate_poses_are_on_the_rollouts_clock(proxy, rollout, logs):
    """The proxy's intermediate poses (native MuJoCo, noise-free) against the differentiable
    rollout's prediction at the hidden truth (MJX) at the same times since the action's
    start: a clock off by 0.1 s would put them ~2 cm apart on these drives (0.2 m/s). The
    prediction minus the log is the Jacobian program's residual times the noise (x, y: both
    measured everywhere); these drives have the fits' batch shape, so it is their program."""
    quiet = dataclasses.replace(proxy, sensors=proxy.sensors.noiseless())
    log = drive_logs(quiet, [flat_spec()] * 2, len(logs), seed=3, probabilities=STRAIGHT, mid_interval=MID_INTERVAL)
    np.testing.assert_allclose(log.mid_t[0], [0.2, 0.4, 0.6, 0.8, 1.0, 1.2])  # before the 1.3 s action's end
    assert np.isnan(log.mid_pose[..., 2:5]).all() and np.isfinite(log.mid_pose[..., [0, 1, 5]]).all()
    moved = np.hypot(*(log.mid_pose[:, 4, :2] - log.start[:, :2]).T)
    assert (moved > 0.15).all(), moved  # driving by 1.0 s
    batch = log_batch(log, rollout.robot, PHYSICS)
    assert batch.mid.shape == log_batch(logs, rollout.robot, PHYSICS).mid.shape == (8, 6, 6)
    r, _ = rollout.jacobian(np.array([TRUE_RADIUS]), batch)
    diff = np.asarray(r)[..., :2] * np.asarray(rollout.config.sigma[:2])  # predicted - logged x, y (m)
    np.testing.assert_array_equal(np.asarray(measured_mask(batch))[..., :2], 1.0)
    np.testing.assert_allclose(diff[:, :-1], 0.0, atol=0.01)  # the intermediate poses
    np.testing.assert_allclose(diff[:, -1], 0.0, atol=0.01)  # the end poses
    assert rollout._fns.get("jacobian", None)._cache_size() == 1  # the fits' program, not one of its own


def test_lapack_free_cholesky_matches_jax_scipy_and_is_scoped():
    """The CPU stand-in for MJX's Cholesky solves (emu_mjx.sysid) against jax.scipy's."""
    import jax
    import jax.numpy as jnp
    import jax.scipy.linalg as jsl

    from emu_mjx.sysid import lapack_free_cholesky

    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 10, 10))
    a = jnp.asarray(a @ a.transpose(0, 2, 1) + 0.1 * np.eye(10), jnp.float32)
    b = jnp.asarray(rng.normal(size=(5, 10)), jnp.float32)
    ref = jax.vmap(lambda m, v: jsl.cho_solve(jsl.cho_factor(m), v))(a, b)
    orig = (jsl.cho_factor, jsl.cho_solve)
    with lapack_free_cholesky():
        got = jax.jit(jax.vmap(lambda m, v: jsl.cho_solve(jsl.cho_factor(m), v)))(a, b)
        assert jsl.cho_factor is not orig[0]
    assert (jsl.cho_factor, jsl.cho_solve) == orig
    np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4, atol=1e-4 * float(jnp.abs(ref).max()))


def test_a_fits_final_loss_and_lm_candidates_share_one_compiled_population(rollout, logs):
    """population_loss pads S to population_size(S): S = 1 (a fit's final loss), 2 and 5
    (Levenberg-Marquardt's ladder) are one program per batch shape, with the unpadded values."""
    from emu_mjx.sysid import population_size

    assert [population_size(n) for n in (1, 5, 8, 9, 16, 17)] == [8, 8, 8, 16, 16, 32]
    batch = log_batch(logs, rollout.robot, PHYSICS)
    thetas = np.array([[0.070], [0.072], [0.075], [0.078], [0.080]])
    five = np.asarray(rollout.population_loss(thetas, batch))
    one = np.asarray(rollout.population_loss(thetas[2:3], batch))
    assert five.shape == (5,) and one.shape == (1,)
    np.testing.assert_allclose(one[0], five[2], rtol=1e-5)
    assert np.argmin(five) == 0  # nearest the hidden 0.070 m
    program = rollout._fns.get("population", None)
    assert program._cache_size() == 1


def test_identifiability_directions_of_one_parameter_are_its_standard_error(rollout, logs):
    from emu_mjx.sysid import identifiability

    ident = identifiability(rollout, logs, np.array([TRUE_RADIUS]))
    (d,) = ident["directions"]
    assert d["name"] == "wheel_radius" and d["direction"] == [1.0]
    assert np.isclose(d["se"], ident["relative_se"][0]) and 0 < d["se"] < 0.01


def test_parameter_combinations_and_the_fits_spread_along_them():
    from emu_mjx.sysid import fits_spread, fitted_physics, parameter_combination

    names = ["friction", "motor_torque", "chassis_mass"]
    assert parameter_combination(names, [0.0, 0.7137, 0.7003]) == "motor_torque * chassis_mass^0.98"
    assert parameter_combination(names, [0.05, 0.7003, -0.7137]) == "chassis_mass / motor_torque^0.98"
    assert parameter_combination(names, [0.0, -0.5, 0.0]) == "motor_torque"
    s = 1 / np.sqrt(2)
    ident = {"directions": [{"direction": [0.0, s, s]}, {"direction": [0.0, s, -s]}, {"direction": [1.0, 0.0, 0.0]}]}
    # two fits that differ by 10 % in torque and in mass: apart along their product only
    spread = fits_spread(ident, [[1.0, 8.0, 8.0], [1.0, 8.8, 8.8]])
    np.testing.assert_allclose(spread, [np.sqrt(2) * np.log(1.1), 0.0, 0.0], atol=1e-12)
    with pytest.raises(ValueError, match="two or more fits"):
        fits_spread(ident, [[1.0, 8.0, 8.0]])
    assert fitted_physics(PhysicsParams().timestep) == PhysicsParams()
    fine = fitted_physics(0.005)
    assert (fine.timestep, fine.iterations, fine.ls_iterations) == (0.005, 8, 12)
    with pytest.raises(ValueError, match="timestep"):
        fitted_physics(0.0)


def test_the_chosen_timestep_is_where_refining_stops_lowering_the_nominal_loss():
    from emu_mjx.sysid import choose_timestep

    def study(*losses):
        return [{"timestep": 0.01 / 2**i, "loss_nominal": v} for i, v in enumerate(losses)]

    assert choose_timestep(study(12.95, 8.92, 8.98)) == 0.005  # the 48 proxy logs of docs/sysid.md
    assert choose_timestep(study(10.0, 9.95, 9.0)) == 0.01  # a 0.5 % gain is no gain
    assert choose_timestep(study(10.0, 8.0, 6.0)) == 0.0025  # still falling: the finest tried
    assert choose_timestep(study(10.0)) == 0.01
    with pytest.raises(ValueError, match="non-empty"):
        choose_timestep([])
    from emu_mjx.sysid import timestep_study

    with pytest.raises(ValueError, match="coarsest to finest"):
        timestep_study(None, RobotParams(), PHYSICS, SysidConfig(params=("wheel_radius",)), [0.005, 0.01])
