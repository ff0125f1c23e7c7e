"""`MjxBackend.with_terrains`: other terrains of the same shape in the same compiled program.

Reference: a fresh `MjxBackend` built on the new terrains (same teleports and actions,
same results), and the number of rollout traces (a counter in the traced body; a new
trace is what a recompile needs)."""

import jax
import numpy as np
import pytest

from emu_mjx import build_terrain, flat_spec, sim_mjx, stepfield_spec
from emu_mjx.sim_mjx import MjxBackend

POSES = np.array([[1.45, 0.55, 0.0], [1.6, 0.4, 0.3]])  # on the fields' blocks


def _drive(backend):
    """A teleport and one action for 2 robots, one on each terrain: (start, end) StepResults."""
    keys = np.asarray(jax.random.split(jax.random.PRNGKey(3), 2))
    ti = np.array([0, 1])
    start = backend.teleport(ti, POSES, keys)
    return start, backend.run_actions(ti, start.state, np.array([1, 3]), keys)


@pytest.fixture(scope="module")
def fields():
    return ([build_terrain(stepfield_spec(seed=s)) for s in (1, 2)],
            [build_terrain(stepfield_spec(seed=s)) for s in (5, 6)])


def test_swapped_terrains_give_a_fresh_backends_rollouts_without_a_new_trace(fields, monkeypatch):
    traces = []
    drive_and_settle = sim_mjx.drive_and_settle

    def counted(*args):
        traces.append(1)
        return drive_and_settle(*args)

    monkeypatch.setattr(sim_mjx, "drive_and_settle", counted)
    first, other = fields
    base = MjxBackend(first)
    r_base = _drive(base)
    n = len(traces)
    assert n == 1  # one program: teleport and actions share a batch bucket and record_every
    swapped = base.with_terrains(other)
    r_swapped = _drive(swapped)
    assert len(traces) == n and base._compiled_fns.compilations == 1
    assert swapped.terrains.blocks is not base.terrains.blocks and base.terrains.blocks.shape == (2, 11, 31)
    r_fresh = _drive(MjxBackend(other))
    assert len(traces) == n + 1
    for a, b in zip(r_swapped, r_fresh):
        np.testing.assert_allclose(a.state.qpos, b.state.qpos, atol=1e-6)
        np.testing.assert_allclose(a.state.qvel, b.state.qvel, atol=1e-5)
        np.testing.assert_array_equal(a.outcome, b.outcome)
    # the terrains mattered: the drop heights (teleport heights lookup) and the ends differ
    assert np.abs(r_swapped[0].state.qpos[:, 2] - r_base[0].state.qpos[:, 2]).max() > 0.005
    assert np.abs(r_swapped[1].pose - r_base[1].pose).max() > 0.005


def test_other_shapes_widths_and_representations_are_refused(fields):
    first, _ = fields
    base = MjxBackend(first)
    with pytest.raises(ValueError, match=r"stack to \(1, 11, 31\)"):
        base.with_terrains(first[:1])
    with pytest.raises(ValueError, match=r"stack to \(2, 11, 53\)"):
        base.with_terrains([build_terrain(flat_spec())] * 2)
    with pytest.raises(ValueError, match="block_width 0.05"):
        base.with_terrains([build_terrain(stepfield_spec(seed=1, nx=22, ny=22, block_width=0.05))] * 2)
    fine = MjxBackend(first, representation="hfield")
    with pytest.raises(ValueError, match="only the 'blocks' representation"):
        fine.with_terrains(first)
