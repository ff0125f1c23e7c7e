"""Terrain specs and imported height grids have documented bounds (emu_mjx.terrain_specs, "Bounds"),
checked before anything is allocated: sizes, extent, heights, levels, seeds and dtypes (real
numbers only); a .npy file's header is checked against the bounds and the file's size before
its data is read. Fuzzed (hypothesis): every generated spec JSON, .npy file and CSV file gives
a spec that builds within the bounds, or a ValueError naming the field or file; nothing else."""

import io
import json
import math
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from emu_mjx import (
    TerrainSpec,
    build_terrain,
    flat_spec,
    grid_spec_from_file,
    height_files,
    irregular_spec,
    random_sequence_specs,
    sequence_spec,
    stepfield_spec,
)
from emu_mjx import terrain_specs as T

FUZZ = settings(max_examples=150, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _nested(depth: int) -> str:
    """A sequence whose field is a sequence whose field is ... ``depth`` levels (JSON text)."""
    return '{"kind": "sequence", "fields": [' * depth + '{"kind": "flat"}' + "]}" * depth


@pytest.mark.parametrize("text, field", [
    ('{"kind": "stepfield", "nx": 100000000, "ny": 100000000}', r"TerrainSpec\.nx: expected an integer in \[1, 1000000\]"),
    ('{"kind": "stepfield", "nx": 990, "ny": 1000}', "TerrainSpec.nx/ny: the built grid would have 1010 x 1000"),
    ('{"kind": "flat", "nx": 1, "ny": 20000, "block_width": 0.1}', "TerrainSpec.nx/ny: the built grid would span"),
    ('{"kind": "stepfield", "levels": 1e30}', "TerrainSpec.levels: expected an integer"),
    ('{"kind": "stepfield", "levels": 1000000000000000000000000000000}', r"TerrainSpec\.levels: expected an integer in \[1, 10000\]"),
    ('{"kind": "stepfield", "levels": 1000}', "TerrainSpec.height_unit/levels: the highest block would be 0.02 m x 999"),
    ('{"kind": "irregular", "pattern": "rails", "pattern_level": 5000}', "TerrainSpec.height_unit/levels"),
    ('{"kind": "stepfield", "height_unit": 1e30}', "TerrainSpec.height_unit"),
    ('{"kind": "grid", "heights": [[0.0, 1e30]]}', r"TerrainSpec\.heights: expected heights <= MAX_HEIGHT = 10\.0 m, got 1e\+30 at row 0, column 1"),
    ('{"kind": "grid", "heights": [[0.0, true]]}', "TerrainSpec.heights: expected real numbers .* got True at row 0, column 1"),
    ('{"kind": "grid", "heights": [[0.0, "0.1"]]}', "TerrainSpec.heights: expected real numbers"),
    ('{"kind": "grid", "heights": [[0.0, NaN]]}', "TerrainSpec.heights: expected finite heights >= 0 m"),
    ('{"kind": "flat", "block_width": 1e-300}', r"TerrainSpec\.block_width: expected a finite number >= 0\.001 and <= 10\.0"),
    ('{"kind": "flat", "flat_before": 1e300}', "TerrainSpec.flat_before"),
    ('{"kind": "flat", "seed": 18446744073709551616}', "TerrainSpec.seed: expected an integer in"),
    ('{"kind": "flat", "nx": ' + "9" * 5000 + "}", "invalid JSON"),
    ("[" * 100_000 + "]" * 100_000, "JSON nested too deeply"),
    (_nested(300), r"TerrainSpec\.fields\[0\]\.kind"),
    (_nested(5000), "JSON nested too deeply"),
    ('{"kind": ["flat"]}', "TerrainSpec.kind"),
])
def test_bad_specs_are_refused_naming_the_field(text, field):
    with pytest.raises(ValueError, match=field):
        TerrainSpec.from_json(text)


@pytest.mark.parametrize("dtype", ["datetime64[s]", "timedelta64[s]", "complex128", "bool", "uint8", "int64", "<U3"])
def test_heights_must_be_a_floating_point_array(dtype, tmp_path):
    with pytest.raises(ValueError, match=f"TerrainSpec.heights: expected real heights in m .*got dtype {re.escape(str(np.dtype(dtype)))}"):
        TerrainSpec(kind="grid", heights=np.zeros((2, 2), dtype))
    np.save(tmp_path / "g.npy", np.zeros((2, 2), dtype))
    with pytest.raises(ValueError, match=r"g\.npy'?: TerrainSpec\.heights: expected a floating-point array"):
        grid_spec_from_file(tmp_path / "g.npy", 0.1)


@pytest.mark.parametrize("dtype", [np.float16, np.float32, np.float64, np.longdouble])
def test_floating_point_grids_of_any_width_are_heights(dtype, tmp_path):
    h = np.array([[0.0, 0.5], [0.25, 0.125]], dtype)
    np.save(tmp_path / "g.npy", h)
    for spec in (TerrainSpec(kind="grid", heights=h), grid_spec_from_file(tmp_path / "g.npy", 0.1)):
        assert spec.heights == ((0.0, 0.5), (0.25, 0.125))


def _npy(path, shape, descr="<f8", body=64):
    with open(path, "wb") as f:
        np.lib.format.write_array_header_1_0(f, {"descr": descr, "fortran_order": False, "shape": shape})
        f.write(b"\0" * body)


def test_a_npy_header_is_checked_before_the_data_is_read(tmp_path):
    p = tmp_path / "g.npy"
    _npy(p, (100000, 100000))  # 80 GB claimed, 64 bytes held: refused by the bound, nothing allocated
    with pytest.raises(ValueError, match=r"g\.npy'?: TerrainSpec\.heights: the header says 100000 x 100000 = "
                                         r"10000000000 cells; at most MAX_BLOCKS"):
        grid_spec_from_file(p, 0.1)
    _npy(p, (500, 500))
    with pytest.raises(ValueError, match=r"the header says 500 x 500 float64 \(2000000 bytes of data\), the file "
                                         r"holds 64 bytes: truncated or damaged"):
        grid_spec_from_file(p, 0.1)
    _npy(p, (2, 4), body=72)  # 8 bytes too many
    with pytest.raises(ValueError, match="the file holds 72 bytes"):
        grid_spec_from_file(p, 0.1)
    _npy(p, (2, 4), body=64)
    assert grid_spec_from_file(p, 0.1).heights == ((0.0,) * 4,) * 2
    _npy(p, (2, 2, 2))
    with pytest.raises(ValueError, match=r"heights: expected a 2-D grid .* got shape \(2, 2, 2\)"):
        grid_spec_from_file(p, 0.1)
    np.save(p, np.array([None, 1.0], dtype=object))  # a pickle inside: refused by the header, never loaded
    with pytest.raises(ValueError, match="got dtype object"):
        grid_spec_from_file(p, 0.1)
    p.write_bytes(b"\x93NUMPY\x01\x00\x10\x00{'descr': (  }  \n")
    with pytest.raises(ValueError, match=r"grid_spec_from_file.path: expected a readable \.npy array"):
        grid_spec_from_file(p, 0.1)


def test_a_csv_file_is_refused_past_its_size_bound_and_when_binary(tmp_path, monkeypatch):
    p = tmp_path / "g.csv"
    p.write_text("0,0.1\n0.2,0\n")
    assert grid_spec_from_file(p, 0.1).ny == 2
    monkeypatch.setattr(height_files, "MAX_CSV_BYTES", 8)
    with pytest.raises(ValueError, match=r"g\.csv'?: 12 bytes, at most MAX_CSV_BYTES = 8"):
        grid_spec_from_file(p, 0.1)
    monkeypatch.undo()
    p.write_bytes(bytes(range(256)))
    with pytest.raises(ValueError, match=r"grid_spec_from_file.path: expected a rectangular CSV of numbers, .*g\.csv"):
        grid_spec_from_file(p, 0.1)


def test_the_bounds_are_exact():
    # 10 + 980 + 10 blocks along x (1 m flat ends of 10 cm blocks) times 1000: exactly MAX_BLOCKS
    t = build_terrain(stepfield_spec(nx=980, ny=1000))
    assert t.blocks.size == T.MAX_BLOCKS
    with pytest.raises(ValueError, match="TerrainSpec.nx/ny"):
        stepfield_spec(nx=981, ny=1000)
    assert TerrainSpec(kind="grid", heights=[[T.MAX_HEIGHT]]).heights == ((10.0,),)
    with pytest.raises(ValueError, match="MAX_HEIGHT"):
        TerrainSpec(kind="grid", heights=[[math.nextafter(T.MAX_HEIGHT, 11.0)]])
    assert stepfield_spec(height_unit=0.01, levels=1001).levels == 1001  # 10 m: the highest block allowed
    with pytest.raises(ValueError, match="TerrainSpec.height_unit/levels"):
        stepfield_spec(height_unit=0.01, levels=1002)
    with pytest.raises(ValueError, match="height_grid.resolution: .* at most MAX_SENSED_CELLS"):
        t.height_grid(0.1 / 11)
    with pytest.raises(ValueError, match=r"random_sequence_specs\.n: expected an integer in \[0, 1000000\]"):
        random_sequence_specs(10**9, seed=0)


# --------------------------------------------------------------------------- fuzzing

JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**70), 2**70) | st.floats() | st.text(max_size=6),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=4), inner, max_size=3),
    max_leaves=5)
SIZES = st.integers(-2, 40) | st.sampled_from([0, 1, 11, 999, 1000, 10**6, 10**8, 2**63])
LENGTHS = st.floats(-1.0, 3.0) | st.sampled_from([0.0, 0.001, 0.05, 0.1, 1e-300, 1e300, 10.0, 1000.0])
VALUES = {
    "kind": st.sampled_from(T.kind_names()) | JSON,
    "block_width": st.sampled_from([0.05, 0.1, 0.2, 1e-4, 0.0, -0.1, 11.0]) | LENGTHS,
    "nx": SIZES, "ny": SIZES,
    "height_unit": st.sampled_from([0.01, 0.02, 0.05, 1.0, 1e30]) | LENGTHS,
    "levels": SIZES, "seed": st.integers(-1, 2**64), "pattern": st.sampled_from(T.PATTERNS) | JSON,
    "pattern_level": SIZES,
    "heights": st.lists(st.lists(st.floats(-0.1, 11.0) | st.sampled_from([0.0, 0.04, 1e30]) | JSON,
                                 min_size=1, max_size=4), max_size=4) | JSON,
    "flat_before": LENGTHS, "flat_after": LENGTHS,
}


BASES = [json.loads(spec.to_json()) for spec in (
    stepfield_spec(seed=1), irregular_spec("ramp", seed=2), flat_spec(), sequence_spec(seed=3),
    TerrainSpec(kind="grid", heights=[[0.0, 0.1], [0.2, 0.0]], block_width=0.05))]


@st.composite
def spec_dicts(draw):
    """A valid spec's dict (each kind) with 0-3 values replaced, some keys dropped or added,
    sometimes inside a sequence's field; or any JSON at all."""
    if draw(st.integers(0, 9)) == 0:
        return draw(JSON)
    d = json.loads(json.dumps(draw(st.sampled_from(BASES))))
    target = d["fields"][draw(st.integers(0, len(d["fields"]) - 1))] if d["fields"] and draw(st.booleans()) else d
    for k in draw(st.lists(st.sampled_from(sorted(VALUES)), max_size=3, unique=True)):
        target[k] = draw(VALUES[k])
    for k in draw(st.lists(st.sampled_from(sorted(d)), max_size=1)):
        d.pop(k)
    d.update(draw(st.dictionaries(st.sampled_from(["colour", "fields", "heights", "nx"]), JSON, max_size=1)))
    return d


def _within_bounds(spec: TerrainSpec) -> None:
    """A spec that was accepted builds, within the bounds, and survives its own JSON."""
    t = build_terrain(spec)
    assert t.blocks.size <= T.MAX_BLOCKS and t.blocks.dtype == np.float32
    assert np.all(np.isfinite(t.blocks)) and t.blocks.min() >= 0 and t.blocks.max() <= T.MAX_HEIGHT
    assert max(t.extent[1] - t.extent[0], t.extent[3] - t.extent[2]) <= T.MAX_EXTENT + 1e-6
    assert TerrainSpec.from_json(spec.to_json()) == spec


def test_fuzzed_spec_json_builds_within_the_bounds_or_raises_value_error():
    seen = {"spec": 0, "refused": 0}

    @FUZZ
    @given(d=spec_dicts())
    def check(d):
        try:
            spec = TerrainSpec.from_json(json.dumps(d))
        except ValueError as e:
            assert "\n" not in str(e) and len(str(e)) < 1000
            seen["refused"] += 1
            return
        seen["spec"] += 1
        _within_bounds(spec)

    check()
    assert seen["spec"] > 10 and seen["refused"] > 50, seen


@settings(FUZZ, max_examples=60)
@given(text=st.text(alphabet='{}[]":,0123456789.-eEnNaI tfrulkind', max_size=80))
def test_fuzzed_spec_text_parses_or_raises_value_error(text):
    try:
        spec = TerrainSpec.from_json(text)
    except ValueError:
        return
    _within_bounds(spec)


DTYPES = st.sampled_from([np.float16, np.float32, np.float64, np.longdouble, np.int8, np.uint8, np.int64, np.bool_,
                          np.complex64, "datetime64[s]", "timedelta64[s]", "<U3"])


@st.composite
def npy_files(draw):
    """(bytes of a .npy file): an array saved by numpy, or a header with a drawn shape and
    dtype over a body of a drawn length, or a saved file cut or extended."""
    how = draw(st.sampled_from(["heights", "saved", "header", "cut"]))
    if how == "heights":  # a plausible grid: floats in [0, 10] m (16, 32 or 64 bits)
        dtype = draw(st.sampled_from([np.float16, np.float32, np.float64]))
        a = draw(hnp.arrays(dtype, hnp.array_shapes(min_dims=2, max_dims=2, max_side=6),
                            elements=st.floats(0, 10, width=np.dtype(dtype).itemsize * 8)))
        buf = io.BytesIO()
        np.save(buf, a)
        return buf.getvalue()
    if how == "header":
        shape = tuple(draw(st.lists(st.integers(0, 10**6), min_size=0, max_size=3)))
        descr = draw(st.sampled_from(["<f8", "<f4", ">f8", "<f2", "|u1", "|b1", "<c16", "<M8[s]", "|O"]))
        body = draw(st.integers(0, 512))
        return _header_bytes(shape, descr) + bytes(body)
    with np.errstate(all="ignore"):
        a = draw(hnp.arrays(DTYPES, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=5)))
    buf = io.BytesIO()
    np.save(buf, a)
    raw = buf.getvalue()
    if how == "cut":
        k = draw(st.integers(0, len(raw) + 16))
        raw = raw[:k] if k <= len(raw) else raw + bytes(k - len(raw))
    return raw


def _header_bytes(shape, descr) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": descr, "fortran_order": False, "shape": shape})
    return buf.getvalue()


def test_fuzzed_npy_grids_import_or_raise_value_error(tmp_path_factory):
    p = tmp_path_factory.mktemp("fuzz_npy") / "g.npy"
    seen = {"spec": 0, "refused": 0}

    @FUZZ
    @given(raw=npy_files(), cell=st.sampled_from([0.05, 0.1, 0.1, 0.0, -1.0, 1e-9]))
    def check(raw, cell):
        p.write_bytes(raw)
        try:
            spec = grid_spec_from_file(p, cell)
        except ValueError as e:
            assert "\n" not in str(e)
            seen["refused"] += 1
            return
        seen["spec"] += 1
        _within_bounds(spec)

    check()
    assert seen["spec"] > 5 and seen["refused"] > 50, seen


def test_fuzzed_csv_grids_import_or_raise_value_error(tmp_path_factory):
    p = tmp_path_factory.mktemp("fuzz_csv") / "g.csv"

    @settings(FUZZ, max_examples=80)
    @given(text=st.text(alphabet="0123456789.,-e\n #nainf\t", max_size=60) | st.binary(max_size=40))
    def check(text):
        p.write_bytes(text if isinstance(text, bytes) else text.encode())
        try:
            spec = grid_spec_from_file(p, 0.1)
        except ValueError:
            return
        _within_bounds(spec)

    check()


def test_a_spec_file_of_the_default_size_is_far_from_the_bounds():
    """The bounds leave room: the paper's sequence is 583 blocks of 10 cm, at most 8 cm high."""
    t = build_terrain(sequence_spec(seed=1))
    assert t.blocks.size * 1000 < T.MAX_BLOCKS and t.blocks.max() * 100 < T.MAX_HEIGHT
