"""Issue 40: every file a command reads back goes through one checked reader
(`emu_mjx.files`), so a damaged one is one line on stderr naming the file and the problem,
exit status 2, never a traceback; and a damaged stage output of a pipeline run is redone, to
the numbers of the first run. Each case damages a copy of one tiny pipeline run folder and
runs the real command (`cloning.app.cli.main`)."""

import glob
import json
import os
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from cloning.app.cli import main
from cloning.app.run import file_sha

PKG = "models/planes_deviations-stuck"


@pytest.fixture(scope="module")
def run_folder(tiny_pipeline_run):
    """A finished tiny pipeline run (tests/cloning/app/conftest.py), never damaged itself."""
    return tiny_pipeline_run


def _write(rel, text):
    return lambda run: (run / rel).write_text(text)


def _truncate(rel):
    return lambda run: os.truncate(run / rel, os.path.getsize(run / rel) // 2)


def _drop_column(rel, column):
    def damage(run):
        t = pq.read_table(run / rel)
        pq.write_table(t.drop([column]), run / rel)
    return damage


def _strip_metadata(rel):
    def damage(run):
        t = pq.read_table(run / rel)
        pq.write_table(t.replace_schema_metadata(None), run / rel)
    return damage


def _drop_metadata_key(rel, key):
    def damage(run):
        t = pq.read_table(run / rel)
        meta = dict(t.schema.metadata)
        del meta[key]
        pq.write_table(t.replace_schema_metadata(meta), run / rel)
    return damage


COMPARE = ["compare", "--run", "RUN", "--out", "RUN/cmp", "--episodes", "1", "--no-progress"]
STUCK_PF = ["stuck-pf", "--run", "RUN", "--no-progress"]
EVALUATE_RUN = ["evaluate", "--run", "RUN", f"RUN/{PKG}", "--out", "RUN/ev", "--no-progress"]
EVALUATE = ["evaluate", f"RUN/{PKG}", "--out", "RUN/ev", "--terrains", "1", "--no-progress"]
EXPORT = ["export", "--dataset", "RUN/dataset.parquet", "--out", "RUN/ex"]
VIEW = ["view", "RUN/dataset.parquet", "--rrd", "RUN/x.rrd", "--no-progress"]

# (damaged file, damage, command, what its one line says after the file's name)
CASES = [
    ("config.json", _write("config.json", "[]"), COMPARE, "expected a JSON object, got list"),
    ("config.json", _truncate("config.json"), STUCK_PF, "not a readable JSON file (JSONDecodeError"),
    ("config.json", _write("config.json", "{}"), EVALUATE_RUN, "missing key 'pipeline'"),
    ("config.json", _write("config.json", '{"pipeline": {"nope": 1}}'), STUCK_PF,
     "its \"pipeline\" settings do not read (PipelineConfig: unknown settings ['nope']"),
    ("dataset.parquet", _write("dataset.parquet", "a text file named .parquet"), EXPORT,
     "read_dataset: not a readable Parquet file (ArrowInvalid"),
    ("dataset.parquet", _truncate("dataset.parquet"), COMPARE, "read_dataset: not a readable Parquet file"),
    ("dataset.parquet", _drop_column("dataset.parquet", "action"), EXPORT, "read_dataset: missing columns ['action']"),
    ("dataset.parquet", _strip_metadata("dataset.parquet"), EXPORT, "read_dataset: expected format 'emu-dataset'"),
    ("dataset.parquet", _drop_metadata_key("dataset.parquet", b"emu.dataset.feature_specs"), EXPORT,
     "read_dataset: its feature specs (schema metadata) do not read (KeyError"),
    ("dataset.parquet", _write("dataset.parquet", "a text file named .parquet"), VIEW,
     "not a readable Parquet file (ArrowInvalid"),
    (f"{PKG}/export.json", _write(f"{PKG}/export.json", "[]"), EVALUATE,
     "not an export record (expected a JSON object, got list)"),
    (f"{PKG}/export.json", _truncate(f"{PKG}/export.json"), EVALUATE, "not an export record (not a readable JSON"),
    (f"{PKG}/emu_controller/model.json", _truncate(f"{PKG}/emu_controller/model.json"), EVALUATE,
     "not complete JSON (truncated or damaged"),
]


def test_a_damaged_file_is_one_line_naming_it_with_exit_status_2(run_folder, tmp_path, capsys):
    wrong = []
    for i, (rel, damage, argv, want) in enumerate(CASES):
        run = tmp_path / f"case{i}"
        shutil.copytree(run_folder, run)
        damage(run)
        capsys.readouterr()
        rc = main([a.replace("RUN", str(run)) for a in argv])
        err = capsys.readouterr().err
        lines = [line for line in err.splitlines() if not line.startswith("[emu]")]
        path = str(run / rel)
        named = next((f for f in (f"{path}: ", f"{path!r}: ") if lines and f in lines[0]), None)  # the runtime quotes it
        ok = (rc == 2 and len(lines) == 1 and lines[0].startswith("emu: error: ") and named is not None
              and want in lines[0].split(named, 1)[1] and "Traceback" not in err)
        if not ok:
            wrong.append((rel, argv[0], want, rc, err[-400:]))
    assert not wrong, wrong


def _episode_files(run):
    return sorted(glob.glob(str(run / "eval" / "evaluation" / "*.npz")))


def _resign(run, path):
    """stages.json records `path`'s new sha256, as if the stage had written it (an edit a
    sha check alone cannot see)."""
    stages = json.loads((run / "stages.json").read_text())
    rel = os.path.relpath(path, run)
    for entry in stages.values():
        if rel in entry.get("outputs", {}):
            entry["outputs"][rel] = file_sha(path)
    (run / "stages.json").write_text(json.dumps(stages))


def test_damaged_stage_outputs_are_redone_to_the_same_numbers(run_folder, tmp_path, capsys):
    """An episodes file that is a zip of other arrays (its sha256 re-signed in stages.json)
    and a truncated one: the pipeline redoes both controllers' episodes, one line each,
    to the first run's results."""
    run = tmp_path / "run"
    shutil.copytree(run_folder, run)
    other, cut = _episode_files(run)[:2]
    np.savez(other[:-4], a=np.arange(3))
    _resign(run, other)
    os.truncate(cut, os.path.getsize(cut) // 2)
    capsys.readouterr()
    assert main(["pipeline", "--config", str(run / "config.json"), "--out", str(run), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert (f"{other}: not an episode results file (missing array 'controller', 'outcome', 'steps', 'poses', "
            f"'actions' (it holds a)); redoing its episodes") in err, err
    assert f"{os.path.relpath(cut, run)} changed since stage" in err, err
    assert "Traceback" not in err
    assert json.loads((run / "report" / "results.json").read_text()) == \
        json.loads((run_folder / "report" / "results.json").read_text())


@pytest.mark.parametrize("damaged", ["[]", '{"episodes/x": [1,'])
def test_a_damaged_stages_json_is_set_aside_and_every_stage_redone(run_folder, tmp_path, capsys, damaged):
    """`emu evaluate`'s own stages.json as `[]` or truncated: one line naming it, the
    episodes redone, the same results."""
    out = tmp_path / "ev"
    argv = ["evaluate", str(run_folder / PKG), "--out", str(out), "--terrains", "1", "--step-budget", "5",
            "--no-progress"]
    assert main(argv) == 0
    first = (out / "results.json").read_text()
    (out / "stages.json").write_text(damaged)
    capsys.readouterr()
    assert main(argv) == 0
    err = capsys.readouterr().err
    want = "expected a JSON object, got list" if damaged == "[]" else "not a readable JSON file (JSONDecodeError"
    assert f"{out / 'stages.json'}: unreadable ({want}" in err and "every stage is redone" in err, err
    assert (out / "results.json").read_text() == first
