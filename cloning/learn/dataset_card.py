"""The dataset card: what a dataset file holds, written beside it by `write_dataset`.

For ``DIR/<stem>.parquet`` (`cloning.learn.dataset`) two files, ``DIR/<stem>.info.json``
and ``DIR/<stem>.README.md`` (named after the dataset, as a run folder holds several:
``dataset.parquet``, ``dataset.human.parquet``, DAgger's ``iter-NN.parquet``).

``info.json``, in the spirit of LeRobot's ``meta/info.json``, is `dataset_info` of the
table and file:

- ``format``, ``version``: the dataset format (`DATASET_FORMAT`, `DATASET_VERSION`);
- ``file``, ``sha256``, ``bytes``: the Parquet file's name, content hash and size;
- ``rows`` (examples), ``episodes`` (source episodes with at least one row),
  ``source_episodes`` (all of them), ``traces`` (the source names), ``instructors``
  (name -> rows), ``actions`` (name -> rows);
- ``seeds``: ``sensor_seed`` (the replay's noise), ``terrain_seeds`` and
  ``instructor_seeds`` (sorted, distinct);
- ``footprint``: the sensing footprint of the rows (m: min, max, rows with none);
- ``extractors``: name -> version, feature count and the column names in the
  extractor's vector order (what `examples` returns as X);
- ``config``: the replay's `DatasetConfig.to_dict`;
- ``features``: column -> {dtype, shape, names, unit, description} for every column
  (its Arrow field metadata, `cloning.learn.dataset.with_column_metadata`; ``names``
  lists the classes of ``action``, else null).

Everything is read from the table and its metadata, so this module needs no other.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

__all__ = ["card_paths", "dataset_info", "dataset_readme", "write_dataset_card"]


def card_paths(path) -> tuple[str, str]:
    """(info.json path, README.md path) of the dataset file at `path`: ``<stem>.info.json``
    and ``<stem>.README.md`` beside it (stem: the file name without ``.parquet``)."""
    path = os.fspath(path)
    stem = path[: -len(".parquet")] if path.endswith(".parquet") else path
    return stem + ".info.json", stem + ".README.md"


def _distinct(col) -> list[int]:
    return sorted(int(v) for v in pc.unique(col).to_pylist() if v is not None)


def _counts(col) -> dict[str, int]:
    return {str(d["values"]): int(d["counts"]) for d in pc.value_counts(col).to_pylist()}


def _dtype(t: pa.DataType) -> str:
    return "string" if pa.types.is_string(t) else str(t.to_pandas_dtype().__name__)


def dataset_info(path, table: pa.Table) -> dict:
    """The card's ``info.json`` object (module docstring) of the dataset `table` as written
    at `path` (its sha256 and size are read from the file)."""
    from emu_mjx.robot import ACTION_NAMES
    from search.shards import file_sha256

    meta = table.schema.metadata or {}
    specs = json.loads(meta.get(b"emu.dataset.feature_specs", b"{}").decode())
    sources = json.loads(meta.get(b"emu.dataset.sources", b"[]").decode())
    config = json.loads(meta.get(b"emu.dataset.config", b"{}").decode())
    fp = table.column("footprint").to_numpy(zero_copy_only=False).astype(np.float64)
    known = fp[np.isfinite(fp)]
    episodes = {(t, int(e)) for t, e in zip(table.column("trace").to_pylist(), table.column("episode").to_pylist())}
    features = {}
    for f in table.schema:
        m = {k.decode(): v.decode() for k, v in (f.metadata or {}).items()}
        features[f.name] = {"dtype": _dtype(f.type), "shape": [1],
                            "names": list(ACTION_NAMES) if f.name == "action" else None,
                            "unit": m.get("unit", ""), "description": m.get("description", "")}
    return {
        "format": meta.get(b"emu.dataset.format", b"").decode(),
        "version": int(meta.get(b"emu.dataset.version", b"0").decode()),
        "file": os.path.basename(os.fspath(path)), "sha256": file_sha256(os.fspath(path)),
        "bytes": os.path.getsize(path), "rows": table.num_rows, "episodes": len(episodes),
        "source_episodes": len(sources), "traces": sorted({s["trace"] for s in sources}),
        "instructors": _counts(table.column("instructor")), "actions": _counts(table.column("action_name")),
        "seeds": {"sensor_seed": config.get("seed"),
                  "terrain_seeds": _distinct(table.column("terrain_seed")), "instructor_seeds": _distinct(table.column("seed"))},
        "footprint": {"unit": "m", "min": float(known.min()) if len(known) else None,
                      "max": float(known.max()) if len(known) else None, "rows_without": int(len(fp) - len(known))},
        "extractors": {ex: {"version": s["version"], "features": len(s["features"]),
                            "columns": [x["name"] for x in s["features"]]} for ex, s in specs.items()},
        "config": config,
        "features": features,
    }


def dataset_readme(info: dict) -> str:
    """The card's short ``README.md`` text from its `dataset_info`."""
    stem = info["file"][: -len(".parquet")] if info["file"].endswith(".parquet") else info["file"]
    fp = info["footprint"]
    span = f"{fp['min']:.2f}-{fp['max']:.2f} m" if fp["min"] is not None else "none"
    ex = "\n".join(f"| {n} | {e['version']} | {e['features']} | "
                   f"{', '.join(sorted({info['features'][c]['unit'] for c in e['columns']}))} |"
                   for n, e in info["extractors"].items())
    seeds = info["seeds"]
    return f"""# {info['file']}

Labelled examples of behavioural cloning (emu, format `{info['format']}` version {info['version']}): one row per
demonstration step, the instructor's action as the class and the features the robot had there.

- rows: {info['rows']} from {info['episodes']} episodes ({info['source_episodes']} source episodes) of
  {len(info['traces'])} traces; instructors: {', '.join(f'{k} {v}' for k, v in info['instructors'].items()) or 'none'}
- seeds: sensor noise {seeds['sensor_seed']}; {len(seeds['terrain_seeds'])} terrain seeds;
  instructor seeds {seeds['instructor_seeds'][:8]}{' ...' if len(seeds['instructor_seeds']) > 8 else ''}
- sensing footprint of the rows: {span} ({fp['rows_without']} rows without one)
- sha256 of the file: `{info['sha256']}` ({info['bytes']} bytes)

| extractor | version | features | units |
|---|---|---|---|
{ex}

Every column's dtype, unit and description are in `{stem}.info.json` (`features`) and in the file itself:

```python
import pyarrow.parquet as pq, pandas as pd
pq.read_schema("{info['file']}").field("pitch").metadata   # {{b'unit': b'rad', b'description': ...}}
pd.read_parquet("{info['file']}").attrs["units"]["pitch"]  # 'rad'
```

`cloning.learn.examples(cloning.learn.read_dataset(path), extractor)` gives (X, y) in the extractor's order;
`emu export --dataset {info['file']}` trains and exports a controller; `emu view {info['file']} --rrd FILE`
writes a rerun recording of its demonstrations.
"""


def write_dataset_card(path, table: pa.Table) -> tuple[str, str]:
    """Write the card of the dataset file `path` (already written from `table`): its
    `dataset_info` as ``<stem>.info.json`` and `dataset_readme` as ``<stem>.README.md``
    (`card_paths`), each atomically. Returns their paths."""
    from emu_mjx.files import atomic_write, atomic_write_json

    info_path, readme_path = card_paths(path)
    info = dataset_info(path, table)
    atomic_write_json(info_path, info)
    atomic_write(readme_path, dataset_readme(info))
    return info_path, readme_path
