"""Evaluation episodes on workers (issue 18, cloning.evaluate.sharded): a cloned controller's
episodes cut into parts and run by a local Ray cluster equal the single-process run array
for array (2 local worker processes: tests/cloning/app/test_scale_out.py). The reference is
`run_episodes` over all the episodes in one process; a part run on its own draws that run's
keys and noise only with `first_episode` and the shifted noise (and visibly not without).
The local Ray cluster: tests/ray_cluster.py.

Cheap by design: 5 random sequence terrains, 10 cycles, native backend."""

import dataclasses

import numpy as np
import pytest

from cloning.core.features import planes_deviations_spec
from cloning.core.stuck import StuckParams
from cloning.deploy.export import export_controller
from cloning.evaluate.cloned import ClonedController, make_sensor
from cloning.evaluate.harness import EpisodeConfig, EpisodeResults, run_episodes
from cloning.evaluate.sharded import part_sensor_noise, run_episodes_sharded
from emu_mjx import build_terrain, make_backend, random_sequence_specs
from search.distributed import Scale

N, CELL, SEED = 5, 0.02, 9
CONFIG = EpisodeConfig(step_budget=10, seed=SEED)
FIELDS = ("outcome", "steps", "poses", "actions", "plain_actions", "qpos", "qvel")


@pytest.fixture(scope="module")
def terrains():
    return [build_terrain(s) for s in random_sequence_specs(N, 71)]


@pytest.fixture(scope="module")
def controller(tmp_path_factory, terrains):
    """A J48 tree of several leaves whose decisions follow the sensor noise, with the Robot
    Stuck rule (so plain_actions are recorded): trained on the features of frames along
    forward drives over the terrains, labelled by two thresholds at the features' medians."""
    from cloning.learn.learners import fit_learner

    root = tmp_path_factory.mktemp("packages")
    d = len(planes_deviations_spec())
    forward = fit_learner("j48", np.random.default_rng(3).normal(size=(20, d)), np.ones(20, int))
    probe = ClonedController(export_controller(forward, str(root / "probe"), extractor="planes_deviations"), "probe")
    sense = make_sensor(terrains, cell=CELL, seed=1)
    drive = run_episodes(probe, make_backend("native", terrains), np.arange(N), EpisodeConfig(step_budget=10, seed=1),
                         sense=sense, record_states=True)
    X = np.array([probe.reset(1).controllers[0].act(sense([e], drive.qpos[e:e + 1, t], t, [0])[0]).features
                  for e in range(N) for t in range(drive.steps[e] + 1)])
    known = np.flatnonzero(~np.isnan(X).any(0))
    j = known[np.argsort(X[:, known].std(0) / (np.abs(X[:, known].mean(0)) + 1e-9))[::-1][:2]]
    m = np.median(X[:, j], 0)
    y = np.where(X[:, j[0]] > m[0], 1, np.where(X[:, j[1]] > m[1], 3, 2))
    pkg = export_controller(fit_learner("j48", X, y, laplace=True), str(root / "tree"), extractor="planes_deviations",
                            stuck=StuckParams(pf=0.5))
    return ClonedController(pkg, "tree")


@pytest.fixture(scope="module")
def reference(terrains, controller):
    backend = make_backend("native", terrains)
    return run_episodes(controller, backend, np.arange(N), CONFIG, sense=make_sensor(terrains, cell=CELL, seed=SEED),
                        record_states=True)


def _assert_equal(r: EpisodeResults, ref: EpisodeResults, sl=slice(None)):
    assert r.controller == ref.controller
    for name in FIELDS:
        a, b = getattr(r, name), getattr(ref, name)[sl]
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name


def test_a_part_draws_the_full_runs_keys_and_noise_only_with_its_offset(terrains, controller, reference):
    backend = make_backend("native", terrains)
    a, b = 2, 5
    shifted = make_sensor(terrains, cell=CELL, rng=part_sensor_noise(SEED, a))
    full = make_sensor(terrains, cell=CELL, seed=SEED)
    qpos = np.nan_to_num(reference.qpos[:, 3])
    frames = full(np.arange(N), qpos, 3, np.arange(a, b))[a:b]
    mine = shifted(np.arange(a, b), qpos[a:b], 3, np.arange(b - a))
    for f, g in zip(frames, mine):
        assert all(np.array_equal(x, y, equal_nan=True) for x, y in zip(f, g))
    r = run_episodes(controller, backend, np.arange(a, b), CONFIG, sense=shifted, record_states=True, first_episode=a)
    _assert_equal(r, reference, slice(a, b))
    assert len(np.unique(reference.actions[reference.actions >= 0])) > 1  # the tree does not ignore its frames
    unshifted = make_sensor(terrains, cell=CELL, seed=SEED)  # the keys right, the noise of episodes 0, 1, 2
    r = run_episodes(controller, backend, np.arange(a, b), CONFIG, sense=unshifted, first_episode=a)
    assert not np.array_equal(r.actions, reference.actions[a:b])
    r = run_episodes(controller, backend, np.arange(a, b), CONFIG, sense=shifted, record_states=True)  # keys wrong
    assert not np.array_equal(r.poses, reference.poses[a:b], equal_nan=True)


def test_a_local_ray_cluster_gives_the_single_process_episodes(terrains, controller, reference, ray_cluster):
    r = run_episodes_sharded(controller, terrains, CONFIG, scale=Scale(ray="auto", workers=2), sensor_cell=CELL,
                             record_states=True, parts=3)
    _assert_equal(r, reference)


def test_a_controller_that_cannot_travel_is_refused(terrains):
    class Local:
        name, needs_frames = "local", False
        act = staticmethod(lambda s, o: (np.ones(1), s))

    with pytest.raises(ValueError, match="controller: 'local' cannot be sent to workers"):
        run_episodes_sharded(Local(), terrains, CONFIG, scale=Scale(workers=2))
    with pytest.raises(ValueError, match="first_episode"):
        run_episodes(Local(), make_backend("native", terrains[:1]), [0], CONFIG, first_episode=-1)


def test_workers_run_repeated_terrains_with_other_robot_parameters_as_one_process(terrains, controller):
    """Fig. 5's use (cloning.app.simreal): many episodes per terrain, in a simulator whose
    robot is not the nominal one (a calibration, a reality proxy's hidden parameters)."""
    from emu_mjx import RobotParams
    from emu_mjx.scene import PhysicsParams

    robot = dataclasses.replace(RobotParams(), motor_torque=0.7 * RobotParams().motor_torque)
    physics = dataclasses.replace(PhysicsParams(), timestep=PhysicsParams().timestep / 2)
    index = np.repeat([3, 1], 3)
    ref = run_episodes(controller, make_backend("native", terrains, robot, physics), index, CONFIG,
                       sense=make_sensor(terrains, cell=CELL, seed=SEED), record_states=True)
    r = run_episodes_sharded(controller, terrains, CONFIG, scale=Scale(workers=2), terrain_index=index, robot=robot,
                             physics=physics, sensor_cell=CELL, record_states=True, parts=3)
    _assert_equal(r, ref)
    nominal = run_episodes(controller, make_backend("native", terrains), index, CONFIG,
                           sense=make_sensor(terrains, cell=CELL, seed=SEED), record_states=True)
    assert not np.array_equal(nominal.poses, ref.poses, equal_nan=True)  # the parameters reached the workers
    with pytest.raises(ValueError, match="terrain_index"):
        run_episodes_sharded(controller, terrains, CONFIG, scale=Scale(workers=2), terrain_index=[0, N])
