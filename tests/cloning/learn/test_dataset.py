"""Dataset: traces replayed through sensors, world model and both extractors into labelled
examples; Parquet round trip with specs and provenance; footprint filter; ARFF; JAX path."""

import dataclasses
import json

import numpy as np
import pytest

from cloning.core import features as F
from cloning.core import world_model as W
from cloning.learn import dataset as D
from cloning.learn.arff import read_arff
from emu_mjx import build_terrain, sequence_spec
from emu_mjx import sensors as S
from emu_mjx.scene import quat_to_matrix
from search.traces import Episode, write_traces

SPEC = sequence_spec(seed=3)
TERRAIN = build_terrain(SPEC)


def episode(n, seed, y0=0.55, footprint=None, instructor="autonomous"):
    x = 0.7 + 0.09 * np.arange(n)
    yaw = 0.03 * np.arange(n)
    qpos = np.zeros((n, 11))
    qpos[:, 0], qpos[:, 1], qpos[:, 2] = x, y0, 0.11
    qpos[:, 3], qpos[:, 6] = np.cos(yaw / 2), np.sin(yaw / 2)
    pose = np.stack([x, np.full(n, y0), yaw], 1)
    fp = np.linspace(0.4, 1.2, n) if footprint is None else footprint
    return Episode(terrain_id=seed, instructor=instructor, terrain_spec=SPEC.to_json(), terrain_seed=3, seed=seed,
                   status="solved", qpos=qpos, qvel=np.zeros((n, 10)), pose=pose, next_pose=pose,
                   action=np.arange(n) % 3 + 1, outcome=np.zeros(n, np.int8), footprint=fp,
                   run=np.zeros(n, np.int16), goal_x=np.full(n, 1.7), key=np.zeros((n, 2), np.uint32))


@pytest.fixture(scope="module")
def trace_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("traces") / "t.parquet"
    write_traces(p, [episode(5, 11), episode(3, 12, y0=0.5, footprint=np.full(3, np.nan), instructor="human")])
    return str(p)


@pytest.fixture(scope="module")
def table(trace_file):
    return D.build_dataset([trace_file], D.DatasetConfig(seed=7))


def test_rows_provenance_and_specs(table):
    assert table.num_rows == 8
    col = lambda k: table.column(k).to_pylist()  # noqa: E731
    assert col("trace") == ["t.parquet"] * 8 and col("episode") == [0] * 5 + [1] * 3
    assert col("step") == [0, 1, 2, 3, 4, 0, 1, 2] and col("instructor")[-1] == "human"
    assert col("action") == [1, 2, 3, 1, 2, 1, 2, 3] and col("action_name")[0] == "forward"
    assert col("sensor_seed") == [7] * 8 and col("terrain_id")[:5] == [11] * 5
    specs = D.dataset_specs(table)
    assert specs["block_patterns"]["version"] == F.BP_VERSION and specs["planes_deviations"]["version"] == F.PD_VERSION
    Xp, y, _ = D.examples(table, "planes_deviations")
    Xb, _, _ = D.examples(table, "block_patterns")
    assert Xp.shape == (8, 100) and Xb.shape == (8, 484) and y.tolist() == col("action")
    assert np.isfinite(Xp).mean() > 0.5 and np.isfinite(Xb).mean() > 0.3
    np.testing.assert_array_equal(Xp[:, -4:], Xb[:, -4:])  # the common features, stored once


def test_replay_fuses_frames_in_order(table):
    """Row k equals the numpy chain sense_numpy -> world model -> extractors over steps 0..k."""
    e = episode(5, 11)
    cfg = D.DatasetConfig(seed=7)
    h, origin = TERRAIN.height_grid(cfg.sensor_cell)
    cam = W.Camera(*S.camera_arrays(cfg.sensors))
    st = W.init_state(cfg.features.world)
    Xp, _, _ = D.examples(table, "planes_deviations")
    goal = np.array([0.0, 1.1, 0.0], np.float32)
    for s in range(5):
        g = np.random.Generator(np.random.PCG64(np.random.SeedSequence([7, 11, 11, s])))
        fr = S.sense_numpy(g, h, cfg.sensor_cell, np.asarray(origin), e.qpos[s, :3], quat_to_matrix(np.asarray(e.qpos[s, 3:7], np.float64), np),
                           goal, cfg.sensors)
        st, _, bp, pd = F.step(st, fr, cam, cfg.features, np)
        np.testing.assert_array_equal(pd, Xp[s])
    # fusion: the last row knows more cells than a single frame would
    one = D.replay_episode(episode(1, 11), cfg)[0]
    assert np.isfinite(D.examples(table, "block_patterns")[0][4]).sum() > np.isfinite(one[0]).sum()


def test_parquet_round_trip_filter_and_arff(table, tmp_path):
    p = D.write_dataset(tmp_path / "d.parquet", table)
    t2 = D.read_dataset(p)
    assert t2.schema.equals(table.schema, check_metadata=True)
    for name in table.schema.names:  # NaN == NaN here (Table.equals says NaN != NaN)
        np.testing.assert_array_equal(np.asarray(t2.column(name).to_pylist(), dtype=object if
                                                 table.schema.field(name).type == "string" else None),
                                      np.asarray(table.column(name).to_pylist(), dtype=object if
                                                 table.schema.field(name).type == "string" else None))
    meta = json.loads(t2.schema.metadata[b"emu.dataset.config"])
    assert meta["seed"] == 7 and meta["backend"] == "numpy"
    src = json.loads(t2.schema.metadata[b"emu.dataset.sources"])
    assert [s["instructor"] for s in src] == ["autonomous", "human"]
    f = D.filter_footprint(t2, 0.5, 1.0)
    fp = np.linspace(0.4, 1.2, 5)
    assert f.column("footprint").to_pylist() == [v for v in fp if 0.5 <= v <= 1.0]
    assert D.filter_footprint(t2, 0.5, 1.0, keep_unknown=True).num_rows == f.num_rows + 3
    a = D.export_arff(tmp_path / "d.arff", t2, "planes_deviations")
    arff = read_arff(a)
    X, y, spec = D.examples(t2, "planes_deviations")
    np.testing.assert_array_equal(np.isnan(arff.X), np.isnan(X))
    np.testing.assert_array_equal(arff.X[~np.isnan(X)], X[~np.isnan(X)].astype(np.float64))
    np.testing.assert_array_equal(arff.y, y)
    with pytest.raises(ValueError, match="expected format"):
        bad = tmp_path / "x.parquet"
        import pyarrow as pa
        import pyarrow.parquet as pq

        pq.write_table(pa.table({"a": [1]}), bad)
        D.read_dataset(bad)


def test_jax_batched_path_agrees_with_numpy():
    """Noiseless sensors: JAX (vmapped imager + scanned world model, chunk padding) vs numpy
    (exact caster) differ only by the ray march's accuracy."""
    e = episode(6, 21)
    sp = S.SensorParams().noiseless()
    bn, pn, fn = D.replay_episode(e, D.DatasetConfig(backend="numpy", sensors=sp))
    bj, pj, fj = D.replay_episode(e, D.DatasetConfig(backend="jax", sensors=sp, chunk=4))  # 2 chunks, 2 padded
    assert bj.shape == bn.shape == (6, 484) and pj.shape == (6, 100) and fj.tolist() == fn.tolist() == [0] * 6
    both = np.isfinite(bn) & np.isfinite(bj)
    assert both.sum() >= 0.95 * np.isfinite(bn).sum()
    # block-edge cells take a few points differently (the march can step past a wall top)
    assert np.mean(np.abs(bn[both] - bj[both]) < 2e-3) > 0.95
    assert np.median(np.abs(bn[both] - bj[both])) < 1e-4
    heights = (np.isfinite(pn) & np.isfinite(pj))[:, 0:96:6]
    assert np.median(np.abs(pn[:, 0:96:6][heights] - pj[:, 0:96:6][heights])) < 1e-3


def test_batched_jax_replay_gives_each_episode_its_own_features():
    """Episodes of different lengths, replayed together (one batch padded to 4, chunks of 4
    steps) or each alone, give the same features and flags: an episode's replay depends on
    the episode alone, not on the batch it shares."""
    eps = [episode(6, 21), episode(3, 22, y0=0.5), episode(0, 23), episode(5, 24, y0=0.6)]
    cfg = D.DatasetConfig(backend="jax", chunk=4, seed=5)
    fns = D.ReplayFunctions()
    together = D.replay_episodes(eps, cfg, fns)
    alone = [D.replay_episode(e, dataclasses.replace(cfg, batch=1), fns) for e in eps]
    assert [t[0].shape for t in together] == [(6, 484), (3, 484), (0, 484), (5, 484)]
    for t, a in zip(together, alone):
        for x, y in zip(t, a):
            np.testing.assert_allclose(x, y, rtol=0, atol=1e-5)
            np.testing.assert_array_equal(np.isnan(x), np.isnan(y))
    assert np.isfinite(together[0][0]).mean() > 0.5


def test_jax_and_numpy_replays_give_the_same_features_from_the_same_frames():
    """The frames the JAX replay fuses (`jax_replay_functions`' frames, noisy) fused by the
    numpy world model and extractors give the JAX replay's features and flags: Block
    Patterns within 1e-4 m; Planes and Deviations too but for the few regions where a
    point lying within float32 rounding of a cell boundary falls into the neighbouring
    cell in one library (test_world_model's parity note), which moves a region's fit by
    up to ~1 cm."""
    import jax.numpy as jnp

    e = episode(5, 31)
    cfg = D.DatasetConfig(backend="jax", chunk=8, seed=2, extractors=("height_patch",))
    frames_fn, _ = D.ReplayFunctions().get(cfg)
    bp_j, pd_j, fl_j, hp_j = D.replay_episode(e, cfg)
    h, origin, goal = (np.asarray(a) for a in D.terrain_arrays(e.terrain_spec, cfg.sensor_cell))
    qpos = np.asarray(e.qpos)
    R = quat_to_matrix(qpos[:, 3:7], np)
    keys = D.frame_keys(cfg.seed, e.terrain_id, e.seed, 5)
    fr = frames_fn(keys[None], jnp.asarray(h[None], jnp.float32), jnp.float32(cfg.sensor_cell),
                   jnp.asarray(origin[None], jnp.float32), jnp.asarray(qpos[None, :, :3], jnp.float32),
                   jnp.asarray(R[None], jnp.float32), jnp.asarray(goal[None]), jnp.ones((1, 5), bool))
    cam = W.Camera(*S.camera_arrays(cfg.sensors))
    st = W.init_state(cfg.features.world, np)
    for s in range(5):
        frame = S.Frame(*(np.asarray(a[0, s]) for a in fr))
        st, _, (bp, pd, hp) = F.step_vectors(st, frame, cam, F.STEP_EXTRACTORS + ("height_patch",), cfg.features, np)
        assert int(st.flags) == fl_j[s]
        for a, b in ((bp, bp_j[s]), (pd, pd_j[s]), (hp, hp_j[s])):
            np.testing.assert_array_equal(np.isnan(a), np.isnan(b))
        for a, b in ((bp, bp_j[s]), (hp, hp_j[s])):  # the Height-Map Patch (a run's extra extractor) as Block Patterns
            ok = ~np.isnan(a)
            np.testing.assert_allclose(a[ok], b[ok], rtol=0, atol=1e-4)
        d = np.abs(pd - pd_j[s])[~np.isnan(pd)]
        assert np.mean(d < 1e-4) > 0.9 and d.max() < 0.03
    assert np.isfinite(bp_j[-1]).mean() > 0.5 and np.isfinite(hp_j[-1]).mean() > 0.5


def test_replay_functions_compile_once_per_settings_and_are_bounded():
    """One `ReplayFunctions` serves every replay with equal settings (compared by value) and
    gives the numbers of a replay that compiles its own; it keeps `max_size` settings."""
    e = episode(6, 21)
    cfg = D.DatasetConfig(backend="jax", chunk=4, seed=3)
    fns = D.ReplayFunctions(max_size=1)
    shared = D.replay_episode(e, cfg, fns)
    again = D.replay_episode(e, dataclasses.replace(cfg), fns)
    table = D.build_dataset([[e]], dataclasses.replace(cfg), functions=fns)
    assert fns.compilations == len(fns) == 1
    own = D.replay_episode(e, cfg)
    for a, b, c in zip(shared, again, own):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    Xp, _, _ = D.examples(table, "planes_deviations")
    np.testing.assert_array_equal(Xp, shared[1])
    # other settings (those of the Height-Map Patch replay above: its compiled program, from the disk cache)
    D.replay_episode(e, dataclasses.replace(cfg, chunk=8, extractors=("height_patch",)), fns)
    assert fns.compilations == 2 and len(fns) == 1
    with pytest.raises(ValueError, match="max_size"):
        D.ReplayFunctions(max_size=0)


def test_bad_config():
    with pytest.raises(ValueError, match="backend"):
        D.DatasetConfig(backend="torch")
    with pytest.raises(ValueError, match="DatasetConfig.batch"):
        D.DatasetConfig(batch=0)
    # 10^9 episodes x 16 steps of two 176 x 144 float32 images: petabytes, refused with the estimate
    with pytest.raises(ValueError, match=r"DatasetConfig.batch: 1000000000 episodes x 16 steps of frames would need about"):
        D.DatasetConfig(backend="jax", batch=10**9)
    D.DatasetConfig(backend="numpy", batch=10**9)  # numpy replays one episode at a time: no JAX call to hold
    with pytest.raises(ValueError, match="extractor"):
        D.feature_spec_of("edges")


def test_replay_on_workers_gives_the_same_table(trace_file, tmp_path):
    """`build_dataset(..., scale=)`: two local worker processes, three parts (one episode
    of each source per part at most, an empty episode among them, and a keep mask): the
    table equals the one replayed in this process, column for column and its metadata."""
    from search.distributed import Scale

    other = tmp_path / "u.parquet"
    write_traces(other, [episode(4, 13, y0=0.6), episode(0, 14), episode(2, 15)])
    keep = [[np.ones(5, bool), np.array([True, False, True])], [np.array([True, True, False, True]),
                                                                  np.zeros(0, bool), np.ones(2, bool)]]
    cfg = D.DatasetConfig(seed=7)
    ref = D.build_dataset([trace_file, str(other)], cfg, keep=keep)
    got = D.build_dataset([trace_file, str(other)], cfg, keep=keep, scale=Scale(workers=2))
    assert ref.num_rows == 5 + 2 + 3 + 2 and got.schema == ref.schema
    assert got.schema.metadata == ref.schema.metadata
    for name in ref.schema.names:
        a, b = got.column(name).to_numpy(zero_copy_only=False), ref.column(name).to_numpy(zero_copy_only=False)
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), name
    assert D.replay_sharded([], cfg, scale=Scale(workers=2)) == []


def _strip_column_metadata(table):
    """The table as a file written before the column metadata existed holds it."""
    import pyarrow as pa

    meta = {k: v for k, v in table.schema.metadata.items() if k != b"PANDAS_ATTRS"}
    return pa.Table.from_arrays(table.columns, schema=pa.schema([f.remove_metadata() for f in table.schema], metadata=meta))


def test_every_column_carries_its_unit_and_description_in_the_file(table, tmp_path):
    """read_schema(...).field(name).metadata: each feature column's unit and description are
    those of its extractor's own FeatureSpec; every column has both."""
    import pyarrow.parquet as pq

    p = D.write_dataset(tmp_path / "d.parquet", table)
    schema = pq.read_schema(p)
    checked = 0
    for ex in F.STEP_EXTRACTORS:
        spec = F.extractor(ex).spec(F.FeatureParams())
        for n, u, d in zip(spec.names, spec.units, spec.descriptions):
            m = schema.field(n).metadata
            assert m[b"unit"] == u.encode() and m[b"description"] == d.encode(), n
            assert ex in m[b"extractors"].decode().split(","), n
            checked += 1
    assert checked == 484 + 100 and {u for ex in F.STEP_EXTRACTORS for u in F.extractor(ex).spec().units} == {"m", "rad"}
    assert schema.field("pitch").metadata[b"extractors"] == b"block_patterns,planes_deviations"  # in both vectors
    for f in schema:
        assert f.metadata is not None and b"unit" in f.metadata and f.metadata[b"description"], f.name
    assert schema.field("footprint").metadata[b"unit"] == b"m" and schema.field("action").metadata[b"unit"] == b""


def test_pandas_gets_units_and_descriptions_as_attrs(table, tmp_path):
    pd = pytest.importorskip("pandas")
    p = D.write_dataset(tmp_path / "d.parquet", table)
    df = pd.read_parquet(p)
    assert set(df.attrs["units"]) == set(df.columns) == set(df.attrs["descriptions"])
    for ex in F.STEP_EXTRACTORS:
        spec = F.extractor(ex).spec()
        assert [df.attrs["units"][n] for n in spec.names] == list(spec.units)
        assert [df.attrs["descriptions"][n] for n in spec.names] == list(spec.descriptions)
    assert df.attrs["units"]["footprint"] == "m" and len(df) == table.num_rows


def test_a_dataset_file_without_column_metadata_still_reads(table, tmp_path):
    """A file written before the field metadata: read_dataset reads it, with the metadata
    added from its stored specs (the same schema as a new file's), and the same values."""
    import pyarrow.parquet as pq

    old = tmp_path / "old.parquet"
    pq.write_table(_strip_column_metadata(table), old)
    assert pq.read_schema(old).field("pitch").metadata is None
    t = D.read_dataset(old)
    assert t.schema.equals(D.read_dataset(D.write_dataset(tmp_path / "new.parquet", table)).schema, check_metadata=True)
    X0, y0, _ = D.examples(table)
    X1, y1, _ = D.examples(t)
    np.testing.assert_array_equal(X0, X1), np.testing.assert_array_equal(y0, y1)


def test_the_dataset_card_describes_the_file_beside_it(table, tmp_path):
    """<stem>.info.json: rows and sha256 equal the Parquet file's, every column with its
    dtype and unit, the sources' seeds and footprint; <stem>.README.md names the sha."""
    import hashlib

    import pyarrow.parquet as pq

    p = D.write_dataset(tmp_path / "d.parquet", table)
    info = json.loads((tmp_path / "d.info.json").read_text())
    assert info["rows"] == pq.ParquetFile(p).metadata.num_rows == 8
    assert info["sha256"] == hashlib.sha256(open(p, "rb").read()).hexdigest() and info["bytes"] == len(open(p, "rb").read())
    schema = pq.read_schema(p)
    assert list(info["features"]) == schema.names
    for f in schema:
        assert info["features"][f.name]["unit"] == f.metadata[b"unit"].decode(), f.name
    assert info["features"]["pitch"] == {"dtype": "float32", "shape": [1], "names": None, "unit": "rad",
                                         "description": F.COMMON[0][2]}
    assert info["features"]["action"]["names"][1] == "forward" and info["features"]["trace"]["dtype"] == "string"
    assert info["episodes"] == 2 and info["instructors"] == {"autonomous": 5, "human": 3}
    assert info["seeds"] == {"sensor_seed": 7, "terrain_seeds": [3], "instructor_seeds": [11, 12]}
    assert info["footprint"] == {"unit": "m", "min": 0.4, "max": 1.2, "rows_without": 3}
    assert info["extractors"]["planes_deviations"]["version"] == F.PD_VERSION
    assert info["extractors"]["block_patterns"]["columns"] == list(F.block_patterns_spec().names)
    readme = (tmp_path / "d.README.md").read_text()
    assert info["sha256"] in readme and "8 from 2 episodes" in readme


def test_config_round_trips_through_its_dict():
    """What a dataset stores as emu.dataset.config gives the config back (emu view senses with it)."""
    cfg = D.DatasetConfig(seed=9, chunk=4, batch=8, sensors=dataclasses.replace(S.SensorParams(), width=40))
    back = D.DatasetConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert back == cfg and back.sensors.width == 40 and back != D.DatasetConfig()


# ------------------------------------------------------------------------------ a run's other extractors

EXTRA = ("height_patch", "paper_both")


@pytest.fixture(scope="module")
def table_extra(trace_file):
    return D.build_dataset([trace_file], D.DatasetConfig(seed=7, extractors=EXTRA))


def test_a_run_s_extractors_add_their_columns_and_specs(table, table_extra, trace_file):
    """`DatasetConfig.extractors`: the paper's columns stay as they are, value for value;
    the Height-Map Patch's columns follow, equal to the extractor on each replayed step's
    fused grid; `paper_both` adds no column (its columns are the paper's) but its spec, and
    its examples are the two paper vectors together; the config records them (a dataset
    of the paper's two alone keeps its old config)."""
    from search.traces import read_traces, table_to_episodes

    hp = F.height_patch_spec().names
    assert table_extra.schema.names == table.schema.names + list(hp[:-len(F.COMMON)])  # the common ones held already
    assert list(D.dataset_specs(table_extra)) == [*F.STEP_EXTRACTORS, *EXTRA]
    assert D.dataset_specs(table_extra)["height_patch"]["version"] == F.HP_VERSION
    for n in table.schema.names:
        a, b = table.column(n).to_numpy(zero_copy_only=False), table_extra.column(n).to_numpy(zero_copy_only=False)
        assert np.array_equal(a, b, equal_nan=a.dtype.kind == "f"), n
    want = [F.height_patch(grid, fr) for e in table_to_episodes(read_traces(trace_file))
            for fr, grid, *_ in D.replay_frames(e, D.DatasetConfig(seed=7))]
    Xh, y, spec = D.examples(table_extra, "height_patch")
    np.testing.assert_array_equal(Xh, np.stack(want))
    assert 0.2 < np.isfinite(Xh[:, :120]).mean() < 1 and Xh.shape == (8, 244)
    Xb, Xp = D.examples(table_extra, "block_patterns")[0], D.examples(table_extra, "planes_deviations")[0]
    np.testing.assert_array_equal(D.examples(table_extra, "paper_both")[0], np.concatenate([Xb, Xp[:, :-4]], 1))
    config = lambda t: json.loads(t.schema.metadata[b"emu.dataset.config"])  # noqa: E731
    assert config(table_extra)["extractors"] == list(EXTRA) and "extractors" not in config(table)
    assert D.DatasetConfig.from_dict(config(table_extra)).extractors == EXTRA
    assert D.replayed_extractors(D.DatasetConfig(extractors=EXTRA)) == ("height_patch",)
    # the paper's own names are held already; a name not registered is refused, naming the setting
    assert D.DatasetConfig(extractors=("block_patterns", "paper_both", "paper_both")).extractors == ("paper_both",)
    with pytest.raises(ValueError, match="DatasetConfig.extractors"):
        D.DatasetConfig(extractors=("edges",))
    with pytest.raises(ValueError, match="holds the columns of block_patterns, planes_deviations, not 'height_patch'"):
        D.examples(table, "height_patch")


def test_an_exported_height_patch_tree_decides_as_the_learner_on_dataset_rows(table_extra, trace_file, tmp_path):
    """J48 on the Height-Map Patch, exported: the numpy-only runtime, fed the replay's
    frames, computes the dataset's rows and gives the learner's P(a|s) and action."""
    import sys

    from cloning.deploy.export import export_controller
    from cloning.learn.learners import fit_learner
    from search.traces import read_traces, table_to_episodes

    X, _, _ = D.examples(table_extra, "height_patch")
    g = np.random.default_rng(0)
    j = int(np.nanargmax(np.nanstd(X[:, 120:240], axis=0))) + 120  # the unknown fraction that varies most
    Xt = np.repeat(X, 40, 0) + g.normal(0, 0.01, (40 * len(X), X.shape[1])).astype(np.float32)
    yt = np.where(Xt[:, j] > np.median(X[:, j]), 1, 3)
    model = fit_learner("j48", Xt, yt)
    assert len(set(model.predict(X))) == 2  # the rows take both branches: not a one-leaf tree
    out = export_controller(model, str(tmp_path / "pkg"), extractor="height_patch", stuck_enabled=False)
    sys.path.insert(0, out)
    try:
        import emu_controller

        ctl = emu_controller.Controller.load()
        assert ctl.extractor == "height_patch" and "site-packages" not in emu_controller.__file__
        e = table_to_episodes(read_traces(trace_file))[0]
        for k, (fr, *_) in enumerate(D.replay_frames(e, D.DatasetConfig(seed=7))):
            d = ctl.act(fr, explain=False)
            np.testing.assert_array_equal(d.features, X[k])
            np.testing.assert_allclose(d.proba, model.predict_proba(X[k:k + 1])[0], rtol=0, atol=1e-12)
            assert d.action == model.predict(X[k:k + 1])[0]
    finally:
        sys.path.remove(out)
        for m in [m for m in sys.modules if m == "emu_controller" or m.startswith("emu_controller.")]:
            del sys.modules[m]
