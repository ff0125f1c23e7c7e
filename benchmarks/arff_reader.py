"""The ARFF reader on one very long data line (issue 40: a reader linear in the line).

    .venv/bin/python benchmarks/arff_reader.py [--values 1000000] [--repeats 3]

Two files of one data line of ``--values`` numbers: one whose header declares that many
attributes less one (and a nominal class), read into an (1, values - 1) array; one whose
header declares 3 attributes, refused with an `ArffError` naming the line's value count,
which needs the whole line tokenised first. Prints the best of the repeats (s) per file, a
table and a JSON line (one process, one core).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _device import cpu_name  # noqa: E402

from cloning.learn.arff import ArffError, read_arff  # noqa: E402


def write_wide(path: str, values: int, attributes: int) -> None:
    """An ARFF file of ``attributes`` numeric attributes and a class {x, y}, then one data
    line of ``values`` - 1 numbers and the class."""
    with open(path, "w") as f:
        f.write("@relation wide\n")
        f.writelines(f"@attribute a{i} numeric\n" for i in range(attributes))
        f.write("@attribute class {x,y}\n@data\n")
        f.write(",".join(["0.5"] * (values - 1) + ["x"]) + "\n")


def best_seconds(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--values", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        ok, bad = os.path.join(tmp, "ok.arff"), os.path.join(tmp, "bad.arff")
        write_wide(ok, args.values, args.values - 1)
        write_wide(bad, args.values, 3)

        def read_ok():
            assert read_arff(ok).X.shape == (1, args.values - 1)

        def read_bad():
            try:
                read_arff(bad)
            except ArffError:
                return
            raise AssertionError("a line of too many values was read")

        for name, fn in (("declared: read", read_ok), ("3 attributes: refused", read_bad)):
            rows.append({"file": name, "values": args.values, "best_s": round(best_seconds(fn, args.repeats), 3)})
    print(f"{'file':24s} {'values':>9s} {'best s':>8s}")
    for r in rows:
        print(f"{r['file']:24s} {r['values']:9d} {r['best_s']:8.3f}")
    print("JSON " + json.dumps({"device": {"cpu": cpu_name(), "cores": 1}, "repeats": args.repeats, "results": rows}))


if __name__ == "__main__":
    main()
