"""Evaluation with the controller inside the JAX loop (cloning.evaluate.episodes_jax) against the
Python harness (cloning.evaluate.harness.run_episodes) on the same MJX backend: Always Forward
and Default MDP give the harness's episodes; trees of one size class in one compiled program,
with the numbers of the unpadded tree."""

import dataclasses

import numpy as np
import pytest

from cloning.core.tree import Tree, predict_proba, proba_from_arrays, tree_arrays, weights_from_arrays
from cloning.evaluate import episodes_jax
from cloning.evaluate.controllers import AlwaysForward
from cloning.evaluate.episodes_jax import (
    CompiledEpisodes,
    MDPPolicy,
    TreePolicy,
    policy_for,
    run_episodes_jax,
    size_class,
)
from cloning.evaluate.harness import EpisodeConfig, run_episodes
from emu_mjx import make_backend
from emu_mjx.sensors import wrap_angle
from search.default_mdp import DefaultMDP


@pytest.fixture(scope="module")
def setup(loop_terrains, loop_backend):
    """Flat ground and a 15 cm step (tests/conftest.py), one MJX backend shared with
    test_stuck_rule. Every tree and Always Forward run records its states, so each is one
    compiled program for the module (and test_stuck_rule's JAX loop runs in the trees' one);
    the Default MDP runs check the results without `record_states`."""
    return loop_terrains, loop_backend


@pytest.fixture(scope="module")
def mdp_compiled(loop_backend):
    """The Default MDP tests' `CompiledEpisodes`: each counts its compilations in it, and
    every setting of one horizon (margin, heading weight and name) is its one program."""
    return CompiledEpisodes(loop_backend)


MDP_CONFIG = EpisodeConfig(step_budget=12, stuck_window=6, seed=2)
TURNING = DefaultMDP(heading_weight=-0.18, name="Default MDP, heading away rewarded")

POSE_TOL = 0.005  # m and rad: flat ground's poses in the two paths (measured: < 2e-5 straight, 2e-3 after 11 turns)
DECISION_TOL = 1e-4  # m and rad: poses equal up to rounding, so the same decisions
GRID_START = 0.4  # m: x where the block grid of `loop_terrains` begins (its 15 cm step 0.3 m further)


def pose_gap(a, b):
    """(T+1,) largest difference of x, y (m) and heading (rad) of one episode's poses
    (T+1, 3) in two runs; 0 where both ended, inf where only one did."""
    d = np.abs(a - b)
    d[:, 2] = np.abs(wrap_angle(a[:, 2] - b[:, 2]))  # headings past +-pi
    gap = d.max(1)
    gap[np.isnan(a[:, 0]) & np.isnan(b[:, 0])] = 0.0
    return np.where(np.isnan(gap), np.inf, gap)


def assert_same_episodes(a, b):
    """The numpy harness's episodes a and the JAX loop's b on `loop_terrains`. Flat ground
    (even episode index): the same outcomes, steps and actions, poses within POSE_TOL. The
    step (odd index): the same actions as long as the poses they are decided on agree to
    DECISION_TOL, and all of it if they never part; they part only at the step. The two
    compiled programs round differently and wheels scrubbing against the step amplify it:
    the same forward pushes part by 6 mm, then 1.0 cm, the Default MDP's by 2.7 mm as it
    arrives, and its near-tied choices then differ, on an AVX2 AMD EPYC (Zen 3); by < 1 cm
    and never in a choice on the VM before (docs/decisions.md, issue 37)."""
    for i in range(len(a.outcome)):
        gap = pose_gap(a.poses[i], b.poses[i])
        parted = np.flatnonzero(gap > (POSE_TOL if i % 2 == 0 else DECISION_TOL))
        t = int(parted[0]) if parted.size else len(gap)
        np.testing.assert_array_equal(a.actions[i, :t], b.actions[i, :t])
        if not parted.size:
            assert (a.outcome[i], a.steps[i]) == (b.outcome[i], b.steps[i]), i
            np.testing.assert_array_equal(a.actions[i], b.actions[i])
        else:  # parted at the step, after the same decisions on the way there
            assert i % 2 == 1 and t >= 2 and a.poses[i, t - 1, 0] > GRID_START, (i, t, gap)


def test_always_forward_matches_the_python_harness(setup, loop_compiled):
    terrains, be = setup
    cfg = EpisodeConfig(step_budget=9, stuck_window=4, seed=2)
    a = run_episodes(AlwaysForward(), be, np.arange(2), cfg, record_states=True)
    b = run_episodes_jax(TreePolicy(), be, terrains, cfg, record_states=True, compiled=loop_compiled)
    assert_same_episodes(a, b)
    assert a.outcome[0] == "goal" and a.outcome[1] in ("stuck", "flipped")
    assert a.plain_actions is None and b.plain_actions is None  # no tree, no rule: nothing to record
    # every cycle's rest state, NaN after the end (DAgger's visited states)
    assert b.qpos.shape == a.qpos.shape == (2, 10, 11) and b.qvel.shape == a.qvel.shape == (2, 10, 10)
    np.testing.assert_array_equal(np.isnan(a.qpos), np.isnan(b.qpos))
    np.testing.assert_allclose(a.qpos[0, :, :3], b.qpos[0, :, :3], atol=POSE_TOL)  # flat ground


def test_default_mdp_matches_the_python_harness(setup, mdp_compiled):
    """The planner on the simulator's pose after each action, in both paths: its own
    settings (straight on, here) and settings that reward heading away from +x (turns and
    spins that follow the pose: forward-left first, then the yaw decides), on episodes 0-1
    and (turning) 3-4; one program for both settings, whatever the planner's name. (Episode 4
    with the planner's own settings is Always Forward's, whose wall contact parted the two
    paths by 5 cm before a flip on the 30 cm wall this file once used: the two compiled
    programs' rounding, amplified.)"""
    terrains, be = setup
    cfg, compiled, turning = MDP_CONFIG, mdp_compiled, TURNING
    for planner, first in ((DefaultMDP(), 0), (turning, 0), (turning, 3)):
        policy = policy_for(planner)
        assert policy == MDPPolicy(planner) and policy.name == planner.name
        a = run_episodes(planner, be, np.arange(2), cfg, first_episode=first)
        b = run_episodes_jax(policy, be, terrains, cfg, compiled=compiled, first_episode=first)
        assert b.controller == planner.name and a.plain_actions is None and b.plain_actions is None
        assert a.qpos is None and b.qpos is None and b.qvel is None  # no record_states: no states kept
        assert_same_episodes(a, b)
        assert planner is turning or set(a.actions[a.actions >= 0].tolist()) == {1}
    assert compiled.compilations == 1  # the settings are the program's arguments
    assert set(a.actions[a.actions >= 0].tolist()) >= {0, 1, 3, 7}  # the turning planner turns, spins, reverses
    renamed = run_episodes_jax(policy_for(DefaultMDP(name="MDP")), be, terrains, cfg, compiled=compiled)
    assert compiled.compilations == 1 and renamed.controller == "MDP"


def test_default_mdp_settings_share_one_program(setup, mdp_compiled):
    """Default MDP settings of one horizon (other margins and heading weights) run in one
    batch of one compiled program, as trees of one size class do (its margin and heading
    weight are traced arguments; the horizon, the 8^H sequences' shape, is baked in), each
    deciding as the numpy harness with its own settings; equal settings under two names are
    one set of episodes. (Bit-identity with the program that baked the default settings in
    was measured when they became arguments: docs/decisions.md, issue 37.)"""
    terrains, be = setup
    narrow = dataclasses.replace(TURNING, margin=0.3, name="Default MDP, turning in a narrow band")  # margin only
    planners = [DefaultMDP(), TURNING, narrow, DefaultMDP(name="MDP")]
    batch = episodes_jax.run_policies_jax([policy_for(p) for p in planners], be, terrains, MDP_CONFIG,
                                          compiled=mdp_compiled)
    assert mdp_compiled.compilations == len(mdp_compiled) == 1 and mdp_compiled.programs()[0]._cache_size() == 1
    assert len({tuple(r.actions.ravel()) for r in batch[:3]}) == 3  # three settings, three behaviours
    np.testing.assert_array_equal(batch[3].poses, batch[0].poses)
    assert [r.controller for r in batch] == [p.name for p in planners]
    for planner, b in zip(planners[:3], batch):
        a = run_episodes(planner, be, np.arange(2), MDP_CONFIG)
        assert_same_episodes(a, b)


def test_policy_for_maps_the_harness_controllers():
    assert policy_for(AlwaysForward()) == TreePolicy() and policy_for(AlwaysForward(name="AF")).name == "AF"
    assert policy_for(DefaultMDP(horizon=2)) == MDPPolicy(DefaultMDP(horizon=2))
    assert policy_for(object()) is None  # no JAX policy: the harness runs it
    with pytest.raises(TypeError, match="policy_for"):
        run_episodes_jax(DefaultMDP(), None, [])


def test_a_cloned_tree_runs_inside_the_loop(setup, loop_compiled, tmp_path):
    from cloning.core.features import planes_deviations_spec
    from cloning.deploy.export import export_controller
    from cloning.evaluate.cloned import ClonedController
    from cloning.learn.learners import fit_learner

    terrains, be = setup
    d = len(planes_deviations_spec())
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, d)).astype(np.float32)
    X[rng.random(X.shape) < 0.2] = np.nan
    y = np.where(np.nan_to_num(X[:, 0]) > 0, 1, 3)  # forward or spin left
    pkg = export_controller(fit_learner("j48", X, y), str(tmp_path / "pkg"), extractor="planes_deviations")
    policy = TreePolicy.from_package(pkg)
    from_controller = policy_for(ClonedController(pkg, "tree", stuck_override=(("pf", 0.5),)))
    assert from_controller.name == "tree" and from_controller.tree.n_nodes == policy.tree.n_nodes
    assert from_controller.stuck.pf == 0.5
    res = run_episodes_jax(policy, be, terrains, EpisodeConfig(step_budget=9, stuck_window=4, seed=1),
                           record_states=True, compiled=loop_compiled)  # the trees' program below
    assert res.n == 2 and set(res.outcome) <= {"goal", "flipped", "stuck", "left_corridor", "budget"}
    acted = res.actions[res.actions >= 0]
    assert len(acted) > 0 and set(acted.tolist()) <= {1, 3}


def _tree(root, n_features: int = 100) -> Tree:
    """A Tree from nested ("split", feature, threshold, missing_left, left, right) and
    ("leaf", class weights (8,)) tuples, stored breadth first (parents before children)."""
    nodes, parent, left, right = [root], [0], [], []
    for i, n in enumerate(nodes):  # grows while it is walked
        if n[0] == "split":
            left.append(len(nodes)), right.append(len(nodes) + 1)
            nodes += [n[4], n[5]]
            parent += [i, i]
        else:
            left.append(-1), right.append(-1)
    split = [n[0] == "split" for n in nodes]
    return Tree(np.array([n[1] if s else -1 for n, s in zip(nodes, split)], np.int32),
                np.array([n[2] if s else np.nan for n, s in zip(nodes, split)]),
                np.array(left, np.int32), np.array(right, np.int32), np.array(parent, np.int32),
                np.array([n[3] if s else 0.5 for n, s in zip(nodes, split)]),
                np.array([np.zeros(8) if s else n[1] for n, s in zip(nodes, split)], np.float64), n_features)


def leaf(*weights):
    return ("leaf", np.array(weights + (0,) * (8 - len(weights)), np.float64))


# Two different trees of one size class (8 nodes, depth 4): A on the corridor offset and
# heading error (features 99, 98), B on the first regions' planes (NaN while unseen, so
# the weight splits between branches).
TREE_A = ("split", 99, 0.0, 0.5, leaf(0, 3, 0, 1), ("split", 98, 0.0, 0.3, leaf(0, 1, 0, 0, 2), leaf(0, 2, 0, 0, 0, 0, 0, 1)))
TREE_B = ("split", 0, 0.05, 0.6, ("split", 1, 0.1, 0.4, leaf(1, 2), leaf(0, 0, 0, 3, 0, 0, 0, 1)),
          ("split", 99, 0.01, 0.5, leaf(0, 1, 0, 0, 1), leaf(0, 4, 1)))


def test_a_padded_tree_has_the_unpadded_weights():
    tree = _tree(TREE_B)
    rng = np.random.default_rng(0)
    X = rng.normal(0, 0.2, size=(500, 100)).astype(np.float32)
    X[rng.random(X.shape) < 0.3] = np.nan
    for missing in ("fractional", "one_side"):
        ref = predict_proba(tree, X, missing=missing)
        arrays = tree_arrays(tree, missing, 32)
        w = weights_from_arrays(arrays, X, 16)
        assert w.shape == (500, 32) and not w[:, tree.n_nodes:].any()
        np.testing.assert_array_equal(w[:, : tree.n_nodes], weights_from_arrays(tree_arrays(tree, missing), X, 2))
        p = proba_from_arrays(arrays, X, 16)
        np.testing.assert_allclose(p, ref, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(p.argmax(1), ref.argmax(1))
    with pytest.raises(ValueError, match="n_nodes"):
        tree_arrays(tree, "fractional", 4)


def test_trees_of_one_size_class_share_one_program(setup):
    """Two trees of one size class run in one compiled program, each with its own
    behaviour. That a padded tree decides as the unpadded one, bit for bit, is
    `test_a_padded_tree_has_the_unpadded_weights` (the program's only tree-dependent part:
    its weights and P(a|s)); the episodes of each tree in a batch against the tree run
    alone are `test_policies_in_one_batch_run_as_each_alone`."""
    from cloning.core.stuck import StuckParams

    terrains, be = setup
    cfg = EpisodeConfig(step_budget=9, stuck_window=4, seed=3)  # Always Forward's budget and window: one program each
    policies = [TreePolicy(_tree(t), stuck=StuckParams(), name=n) for t, n in ((TREE_A, "A"), (TREE_B, "B"))]
    assert [p.tree.n_nodes for p in policies] == [5, 7]
    assert size_class(policies[0].tree) == size_class(policies[1].tree) == (8, 4)
    compiled = CompiledEpisodes(be)
    padded = [run_episodes_jax(p, be, terrains, cfg, compiled=compiled, record_states=True) for p in policies]
    assert compiled.compilations == len(compiled) == 1 and compiled.programs()[0]._cache_size() == 1
    assert padded[0].actions.tolist() != padded[1].actions.tolist()  # two trees, two behaviours
    for a in padded:
        np.testing.assert_array_equal(a.plain_actions >= 0, a.actions >= 0)  # -1 exactly after the end


def test_policies_in_one_batch_run_as_each_alone(setup):
    """Five trees (both extractors, with and without the Robot Stuck rule, two pfs) in one
    `run_policies_jax` batch of 10 episodes, cut into calls of 8 (the last padded), give
    each tree's episodes run alone, from one compiled program; the baselines in the same
    call give theirs; the loop's own sensor keys passed as `sense_keys` change nothing."""
    import jax

    from cloning.core.stuck import StuckParams

    terrains, be = setup
    cfg = EpisodeConfig(step_budget=9, stuck_window=4, seed=3)  # the previous test's: its program again
    BP_A = ("split", 483, 0.0, 0.5, leaf(0, 3, 0, 1), ("split", 482, 0.0, 0.3, leaf(0, 1, 0, 0, 2),
                                                       leaf(0, 2, 0, 0, 0, 0, 0, 1)))
    trees = [TreePolicy(_tree(TREE_A), stuck=StuckParams(), name="A"),
             TreePolicy(_tree(TREE_B), name="B, no rule"),
             TreePolicy(_tree(TREE_B), stuck=StuckParams(pf=0.3), name="B, pf 0.3"),
             TreePolicy(_tree(BP_A, 484), "block_patterns", stuck=StuckParams(pf=0.5), name="BP A"),
             TreePolicy(_tree(TREE_A), name="A, no rule")]
    compiled = CompiledEpisodes(be)
    batch = episodes_jax.run_policies_jax([*trees, TreePolicy()], be, terrains, cfg, compiled=compiled, max_batch=8,
                                          record_states=True)
    assert compiled.compilations == 2  # the trees' program and Always Forward's
    alone = [run_episodes_jax(p, be, terrains, cfg, compiled=compiled, record_states=True) for p in trees]
    assert compiled.compilations == 2
    for a, b in zip(batch, alone):
        assert a.controller == b.controller and list(a.outcome) == list(b.outcome)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.plain_actions, b.plain_actions)
        np.testing.assert_array_equal(a.poses, b.poses)
        np.testing.assert_array_equal(a.qpos, b.qpos)
    assert len({tuple(r.actions.ravel()) for r in batch[:5]}) >= 3
    ruled = [r for r, p in zip(batch, trees) if p.stuck is not None]
    unruled = [r for r, p in zip(batch, trees) if p.stuck is None]
    assert all(np.array_equal(r.actions, r.plain_actions) for r in unruled)
    forward = run_episodes_jax(TreePolicy(), be, terrains, cfg, compiled=compiled, record_states=True)
    np.testing.assert_array_equal(batch[-1].poses, forward.poses)
    own = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(cfg.seed + 7919), i))(np.arange(2))
    again = run_episodes_jax(trees[2], be, terrains, cfg, compiled=compiled, sense_keys=np.asarray(own),
                             record_states=True)
    np.testing.assert_array_equal(again.actions, alone[2].actions)
    assert ruled and compiled.compilations == 2
    with pytest.raises(ValueError, match="sense_keys"):
        run_episodes_jax(trees[0], be, terrains, cfg, compiled=compiled, sense_keys=np.zeros((3, 2), np.uint32))
    with pytest.raises(ValueError, match="max_batch"):
        episodes_jax.run_policies_jax(trees, be, terrains, cfg, compiled=compiled, max_batch=0)


def test_compiled_episodes_are_bounded_and_belong_to_one_backend(setup):
    from cloning.core.features import FeatureParams
    from emu_mjx.sensors import SensorParams

    terrains, be = setup
    compiled = CompiledEpisodes(be, max_size=2)  # programs are built here, compiled at their first call
    key = episodes_jax.EpisodeProgram("forward", None, 1, False, EpisodeConfig(), 0.01, SensorParams(), FeatureParams(), (),
                                "float32")
    keys = [dataclasses.replace(key, episode=EpisodeConfig(step_budget=n)) for n in (1, 2, 3)]
    first = compiled.program(keys[0])
    compiled.program(keys[1])
    assert compiled.program(dataclasses.replace(keys[0])) is first  # by value, and now the most recent
    compiled.program(keys[2])  # evicts keys[1], the least recently used
    assert len(compiled) == 2 and compiled.compilations == 3 and compiled.programs()[0] is first
    assert compiled.program(keys[1]) is not None and compiled.compilations == 4
    with pytest.raises(ValueError, match="another backend"):
        run_episodes_jax(TreePolicy(), make_backend("mjx", terrains[:1]), terrains[:1], compiled=compiled)
    with pytest.raises(ValueError, match="max_size"):
        CompiledEpisodes(be, max_size=0)


def test_first_episode_draws_the_keys_of_the_python_harness(setup, loop_compiled):
    """`first_episode` offsets the JAX loop's simulator keys exactly as the harness's (the
    two agree on Always Forward, as in the first test), and it changes them."""
    terrains, be = setup
    cfg = EpisodeConfig(step_budget=9, stuck_window=4, seed=2)  # the first test's: its compiled program again
    a = run_episodes(AlwaysForward(), be, np.arange(2), cfg, first_episode=5)
    b = run_episodes_jax(TreePolicy(), be, terrains, cfg, first_episode=5, record_states=True, compiled=loop_compiled)
    c = run_episodes_jax(TreePolicy(), be, terrains, cfg, record_states=True, compiled=loop_compiled)
    assert_same_episodes(a, b)
    assert np.nanmax(np.abs(b.poses[:, 0] - c.poses[:, 0])) > 1e-5  # other teleport jitter
    with pytest.raises(ValueError, match="first_episode"):
        run_episodes_jax(TreePolicy(), be, terrains, cfg, first_episode=-1)


def test_the_jax_loop_records_the_rules_changes_as_the_harness_does(loop_terrains, loop_backend, loop_compiled,
                                                                     forward_leaf, tmp_path):
    """On MJX: the JAX loop's plain actions equal its actions with the rule off; with it on
    they differ where the rule left "forward", at the same steps as the numpy harness with
    the package (a one-leaf tree's choice does not depend on the sensor noise draws, which
    differ between the two paths). Run on the JAX loop tests' flat ground and 15 cm step
    (tests/conftest.py) with this file's settings (a 9-cycle budget, a 4-cycle stuck
    window), so this is the trees' compiled program of the tests above, in the same process
    (test_stuck_rule holds the rule's native claims); pf = 0.2 leaves the leaf after 3
    failed tries, inside the window."""
    from cloning.core.stuck import StuckParams, tries_to_switch
    from cloning.deploy.export import export_controller
    from cloning.evaluate.cloned import ClonedController, make_sensor

    FORWARD = 1
    terrains, mjx = loop_terrains, loop_backend
    cfg = EpisodeConfig(step_budget=9, stuck_window=4, seed=0)
    proba = forward_leaf.predict_proba(np.zeros((1, 100), np.float32))[0]
    assert tries_to_switch(proba, 0.2) < cfg.stuck_window
    off_pkg, on_pkg = (export_controller(forward_leaf, str(tmp_path / f"pkg-{on}"), extractor="planes_deviations",
                                         stuck=StuckParams(pf=0.2), stuck_enabled=on) for on in (False, True))
    compiled = loop_compiled
    off, on = (run_episodes_jax(TreePolicy.from_package(pkg), mjx, terrains, cfg, sensor_cell=0.01, compiled=compiled,
                                record_states=True) for pkg in (off_pkg, on_pkg))
    np.testing.assert_array_equal(off.plain_actions, off.actions)
    assert all(np.all(off.actions[i, : off.steps[i]] == FORWARD) for i in range(len(terrains)))
    assert off.outcome[0] == "goal" and off.outcome[1] in ("stuck", "flipped")  # flat ground; into the step
    changed = on.actions != on.plain_actions
    assert changed[1].any() and not changed[0].any() and np.all(on.plain_actions[changed] == FORWARD)
    np.testing.assert_array_equal(on.plain_actions >= 0, on.actions >= 0)
    first = int(np.argmax(changed[1]))  # the same drive as without the rule until the rule acts
    np.testing.assert_array_equal(on.actions[1, :first], off.actions[1, :first])
    harness = run_episodes(ClonedController(on_pkg, "forward leaf"), mjx, np.arange(len(terrains)), cfg,
                           sense=make_sensor(terrains, cell=0.01, seed=0))
    assert list(harness.outcome) == list(on.outcome)
    np.testing.assert_array_equal(harness.actions, on.actions)
    np.testing.assert_array_equal(harness.plain_actions, on.plain_actions)
