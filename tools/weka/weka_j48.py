"""Run the real Weka 3.8.7 J48 (from Maven Central) on ARFF files and parse its output.

Usage as a script:
    python tools/weka/weka_j48.py train.arff test.arff      # prints the J48 output

The classpath is resolved once with ``mvn dependency:build-classpath`` on the pom.xml
beside this file (weka-stable 3.8.7 and its dependencies) and cached in
``~/.cache/emu-weka/classpath-3.8.7.txt``.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
WEKA_VERSION = "3.8.7"
CACHE = Path(os.environ.get("EMU_WEKA_CACHE", Path.home() / ".cache" / "emu-weka"))


def java_and_mvn_available() -> bool:
    return shutil.which("java") is not None and shutil.which("mvn") is not None


def weka_classpath(timeout: float = 600) -> str:
    """Resolve (and cache) the runtime classpath of weka-stable 3.8.7."""
    cp_file = CACHE / f"classpath-{WEKA_VERSION}.txt"
    if cp_file.exists():
        cp = cp_file.read_text().strip()
        if cp and all(Path(p).exists() for p in cp.split(os.pathsep)):
            return cp
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = cp_file.with_suffix(".tmp")
    subprocess.run(
        ["mvn", "-q", "-f", str(HERE / "pom.xml"), "dependency:build-classpath", f"-Dmdep.outputFile={tmp}"],
        check=True, timeout=timeout, capture_output=True,
    )
    # keep jars only (the resolved classpath also lists a .pom, which Weka's class
    # discovery cannot open)
    jars = [p for p in tmp.read_text().strip().split(os.pathsep) if p.endswith(".jar")]
    tmp.write_text(os.pathsep.join(jars))
    os.replace(tmp, cp_file)
    return cp_file.read_text().strip()


def run_j48(train_arff, test_arff, options=("-C", "0.25", "-M", "2"), repeats: int = 1,
            timeout: float = 600) -> dict:
    """Train Weka's J48 on train_arff and give its class distributions on test_arff.

    Runs ``J48Check.java`` (beside this file) as a Java single-file program. Returns
    ``pred`` (first max of each distribution, as Weka's prediction output), ``dist``
    (full-precision distributions), ``n_leaves``, ``size`` (Weka's measureTreeSize),
    ``tree_text`` (J48's toString), ``build_s_first`` (first build, JVM cold),
    ``build_s_best`` (best of ``repeats`` builds), ``wall_s`` and ``stdout``.
    """
    cp = weka_classpath()
    cmd = ["java", "-Xmx2g", "-cp", cp, str(HERE / "J48Check.java"), str(train_arff), str(test_arff),
           *options, "-repeats", str(int(repeats))]
    t0 = time.perf_counter()
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    wall = time.perf_counter() - t0
    if res.returncode != 0:
        raise RuntimeError(f"Weka J48 failed ({res.returncode}): {res.stderr[-2000:]}")
    return {**parse_check_output(res.stdout), "wall_s": wall, "stdout": res.stdout}


def parse_check_output(out: str) -> dict:
    vals: dict = {"dist": []}
    tree_lines: list[str] = []
    in_tree = False
    for ln in out.splitlines():
        if ln == "TREE_BEGIN":
            in_tree = True
        elif ln == "TREE_END":
            in_tree = False
        elif in_tree:
            tree_lines.append(ln)
        elif ln.startswith("DIST"):
            vals["dist"].append([float(v) for v in ln.split()[1:]])
        elif ln.startswith(("LEAVES ", "SIZE ", "BUILD_NS_FIRST ", "BUILD_NS_BEST ")):
            k, v = ln.split()
            vals[k] = int(v)
    pred = []
    for d in vals["dist"]:
        best, idx = d[0], 0
        for k, v in enumerate(d):  # weka.core.Utils.maxIndex: first strict maximum
            if v > best:
                best, idx = v, k
        pred.append(idx)
    return {
        "pred": pred,
        "dist": vals["dist"],
        "n_leaves": vals.get("LEAVES"),
        "size": vals.get("SIZE"),
        "build_s_first": vals.get("BUILD_NS_FIRST", 0) / 1e9,
        "build_s_best": vals.get("BUILD_NS_BEST", 0) / 1e9,
        "tree_text": "\n".join(tree_lines).strip("\n"),
    }


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    r = run_j48(sys.argv[1], sys.argv[2])
    print(r["stdout"])
