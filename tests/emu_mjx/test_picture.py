"""Tests for emu_mjx.picture: draw_terrain writes a real, non-blank PNG."""

from __future__ import annotations

import numpy as np
import pytest

from emu_mjx import build_terrain, irregular_spec, sequence_spec
from emu_mjx.picture import draw_terrain, robot_footprint

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _pixels(path):
    import matplotlib.image as mpimg

    return mpimg.imread(path)


def test_draw_terrain_writes_non_blank_png(tmp_path):
    t = build_terrain(sequence_spec(seed=3))
    x = np.linspace(0.5, 3.0, 12)
    poses = np.stack([x, 0.55 + 0.1 * np.sin(3 * x), 0.3 * np.cos(3 * x)], axis=1)
    out = draw_terrain(t, tmp_path / "seq.png", poses=poses, robot_pose=poses[-1],
                       goal_x=1.5, title="sequence seed 3")
    assert out == str(tmp_path / "seq.png")
    data = (tmp_path / "seq.png").read_bytes()
    assert data.startswith(PNG_MAGIC) and len(data) > 10_000
    img = _pixels(out)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    flat = img.reshape(-1, img.shape[-1])
    assert len(np.unique(flat, axis=0)) > 20
    assert not list(tmp_path.glob(".draw_terrain.*"))  # temporary file renamed away


def test_draw_terrain_plain(tmp_path):
    out = draw_terrain(build_terrain(irregular_spec("steps")), tmp_path / "plain.png")
    assert len(np.unique(_pixels(out).reshape(-1, 4), axis=0)) > 1


def test_draw_terrain_bad_poses(tmp_path):
    t = build_terrain(irregular_spec("rails"))
    with pytest.raises(ValueError, match="poses"):
        draw_terrain(t, tmp_path / "x.png", poses=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="robot_pose"):
        draw_terrain(t, tmp_path / "x.png", robot_pose=(1.0, 2.0))
    assert not (tmp_path / "x.png").exists()


def test_robot_footprint_rotation():
    c = robot_footprint((1.0, 2.0, np.pi / 2), size=(0.4, 0.2))
    # yaw 90 deg: length along +y
    np.testing.assert_allclose(np.ptp(c[:, 0]), 0.2, atol=1e-12)
    np.testing.assert_allclose(np.ptp(c[:, 1]), 0.4, atol=1e-12)
    np.testing.assert_allclose(c.mean(axis=0), [1.0, 2.0], atol=1e-12)
