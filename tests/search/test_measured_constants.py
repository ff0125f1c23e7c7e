"""The planners' measured constants, re-measured with the functions that measured them.

`search.default_mdp.FLAT_GROUND_EFFECTS` comes from `emu actions`
(`emu_mjx.driving.action_effects`), `search.astar.FLAT_FORWARD_PROGRESS` from
`search.astar.measure_flat_forward`. A change of the robot or the physics that moves an
atomic action's effect by more than the tolerance (well inside the run-to-run spread of
3-5 mm and 0.5-1.4 deg) makes these tests fail, and the constants must be re-measured.
"""

import numpy as np
import pytest

from emu_mjx.driving import action_effects
from search.astar import FLAT_FORWARD_PROGRESS, PROGRESS_MARGIN, measure_flat_forward
from search.default_mdp import FLAT_GROUND_EFFECTS

DIST_TOL = 0.002  # m
TURN_TOL = 0.5  # deg


@pytest.fixture(scope="module")
def effects():
    return action_effects("native", seed=0, runs=8)


def test_flat_ground_effects_match_emu_actions(effects):
    measured = np.array([[r["forward_m"][0], r["left_m"][0], r["turn_deg"][0]] for r in effects])
    table = np.column_stack([FLAT_GROUND_EFFECTS[:, 0], FLAT_GROUND_EFFECTS[:, 1], np.degrees(FLAT_GROUND_EFFECTS[:, 2])])
    np.testing.assert_allclose(measured[:, :2], table[:, :2], atol=DIST_TOL)
    np.testing.assert_allclose(measured[:, 2], table[:, 2], atol=TURN_TOL)


def test_flat_forward_progress_matches_its_measurement():
    m = measure_flat_forward("native", n=16, seed=0)
    assert abs(m["forward_mean"] - FLAT_FORWARD_PROGRESS) < DIST_TOL
    # the heuristic is admissible only if no action beats the per-step progress by much
    assert m["max_any_action"] < FLAT_FORWARD_PROGRESS * PROGRESS_MARGIN
