"""The `emu` command as a user runs it."""

import json
import os
import subprocess
import sys

from cloning.app.cli import main


def test_terrain_show_writes_a_png(tmp_path):
    out = tmp_path / "t.png"
    assert main(["terrain", "show", "--seed", "4", "--pose", "1.5,0.5,0.3", "--out", str(out)]) == 0
    assert out.stat().st_size > 10_000


def test_terrain_show_from_a_spec_file_and_a_bad_spec(tmp_path, capsys):
    from emu_mjx import stepfield_spec

    spec = tmp_path / "s.json"
    spec.write_text(stepfield_spec(seed=2).to_json())
    assert main(["terrain", "show", "--spec", str(spec), "--out", str(tmp_path / "s.png")]) == 0
    spec.write_text('{"kind": "stepfield", "levels": 0}')
    assert main(["terrain", "show", "--spec", str(spec), "--out", str(tmp_path / "bad.png")]) == 2
    assert "levels" in capsys.readouterr().err


def test_drive_writes_a_report(tmp_path):
    out = tmp_path / "report"
    assert main(["drive", "--terrains", "2", "--seed", "1", "--max-steps", "6", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["terrains"] == 2 and len(summary["always_forward"]) == 2
    assert (out / "report.md").read_text().startswith("# emu drive report")
    assert all((out / d["picture"]).exists() for d in summary["always_forward"])
    fwd = summary["action_effects_flat"][1]
    assert fwd["action"] == "forward" and fwd["forward_m"][0] > 0.15


def test_console_script_is_installed():
    exe = os.path.join(os.path.dirname(sys.executable), "emu")
    r = subprocess.run([exe, "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "pipeline" in r.stdout


def test_export_command_writes_a_package(tmp_path):
    """`emu export`: dataset -> J48 -> a package that loads with its own runtime."""
    import numpy as np
    import pyarrow as pa

    from cloning.core.features import block_patterns_spec, planes_deviations_spec
    from cloning.evaluate.cloned import load_runtime
    from cloning.learn.dataset import DatasetConfig, feature_columns, write_dataset

    cols = feature_columns(DatasetConfig().features)
    rng = np.random.default_rng(0)
    n = 60
    data = {c: rng.normal(size=n).astype(np.float32) for c in cols}
    data.update(trace=["t"] * n, episode=np.zeros(n, np.int32), terrain_id=np.zeros(n, np.int64),
                step=np.arange(n, dtype=np.int32), instructor=["autonomous"] * n, footprint=np.full(n, 0.7),
                terrain_seed=np.zeros(n, np.int64), seed=np.zeros(n, np.int64), sensor_seed=np.zeros(n, np.int64),
                action=np.where(data[cols[0]] > 0, 1, 3).astype(np.int8), action_name=["x"] * n,
                flags=np.zeros(n, np.int32))
    import json

    meta = {"emu.dataset.format": "emu-dataset", "emu.dataset.version": "1",
            "emu.dataset.feature_specs": json.dumps({"block_patterns": block_patterns_spec().to_dict(),
                                                     "planes_deviations": planes_deviations_spec().to_dict()})}
    table = pa.table(data).replace_schema_metadata(meta)
    ds = tmp_path / "d.parquet"
    write_dataset(str(ds), table)
    out = tmp_path / "pkg"
    assert main(["export", "--dataset", str(ds), "--out", str(out)]) == 0
    runtime = load_runtime(str(out))
    runtime.load_model_file(str(out / "emu_controller" / "model.json"))
