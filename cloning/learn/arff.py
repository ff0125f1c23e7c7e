"""ARFF files for Weka: numeric attributes, a nominal class last, '?' for unknown (NaN).

Values are written with ``repr`` (shortest round-trip decimal), so Java's
``Double.parseDouble`` reads back exactly the same doubles. Optional instance weights use
Weka's ``{w}`` suffix. The file is written to a temporary name and renamed.
"""

from __future__ import annotations

import re
from typing import Sequence

import numpy as np

from emu_mjx.files import atomic_write

__all__ = ["write_arff", "read_arff", "ArffData"]

_SAFE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")


def _quote(name: str) -> str:
    if _SAFE.match(name):
        return name
    return "'" + name.replace("\\", "\\\\").replace("'", "\\'") + "'"


def _unquote(tok: str) -> str:
    tok = tok.strip()
    if len(tok) >= 2 and tok[0] == tok[-1] and tok[0] in "'\"":
        inner = tok[1:-1]
        return re.sub(r"\\(.)", r"\1", inner)
    return tok


def write_arff(path, X, y, class_names: Sequence[str], feature_names: Sequence[str] | None = None,
               relation: str = "emu", sample_weight=None, class_attribute: str = "class",
               comments: Sequence[str] = ()) -> None:
    """Write X (n, d) float (NaN -> '?') and y (n,) int class ids to an ARFF file; each of
    ``comments`` becomes a ``%`` line at the top (Weka ignores them)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X: expected shape (n, d), got {X.shape}")
    n, d = X.shape
    y = np.asarray(y)
    if y.shape != (n,):
        raise ValueError(f"y: expected shape ({n},), got {y.shape}")
    K = len(class_names)
    if n and (y.min() < 0 or y.max() >= K):
        raise ValueError(f"y: class ids must be in [0, {K})")
    if feature_names is None:
        feature_names = [f"x{i}" for i in range(d)]
    if len(feature_names) != d:
        raise ValueError(f"feature_names: expected {d} entries, got {len(feature_names)}")
    if sample_weight is not None:
        sample_weight = np.asarray(sample_weight, dtype=np.float64)
        if sample_weight.shape != (n,):
            raise ValueError(f"sample_weight: expected shape ({n},), got {sample_weight.shape}")
    lines = [f"% {c}".rstrip() for text in comments for c in str(text).splitlines()]
    lines += [f"@relation {_quote(relation)}", ""]
    lines += [f"@attribute {_quote(f)} numeric" for f in feature_names]
    lines.append(f"@attribute {_quote(class_attribute)} {{{','.join(_quote(c) for c in class_names)}}}")
    lines += ["", "@data"]
    cls = [_quote(c) for c in class_names]
    for i in range(n):
        row = ["?" if np.isnan(v) else repr(float(v)) for v in X[i]]
        row.append(cls[int(y[i])])
        s = ",".join(row)
        if sample_weight is not None:
            s += ",{" + repr(float(sample_weight[i])) + "}"
        lines.append(s)
    atomic_write(path, "\n".join(lines) + "\n")


class ArffData:
    """What :func:`read_arff` returns."""

    def __init__(self, X, y, feature_names, class_names, relation, sample_weight):
        self.X = X
        self.y = y
        self.feature_names = feature_names
        self.class_names = class_names
        self.relation = relation
        self.sample_weight = sample_weight


def _split_csv(line: str) -> list[str]:
    out, cur, q = [], [], None
    i = 0
    while i < len(line):
        ch = line[i]
        if q:
            if ch == "\\" and i + 1 < len(line):
                cur.append(ch + line[i + 1])
                i += 2
                continue
            if ch == q:
                q = None
            cur.append(ch)
        elif ch in "'\"":
            q = ch
            cur.append(ch)
        elif ch == ",":
            out.append("".join(cur).strip())
            cur = []
        else:
            cur.append(ch)
        i += 1
    out.append("".join(cur).strip())
    return out


def read_arff(path) -> ArffData:
    """Read an ARFF file of numeric attributes and one nominal class attribute (last)."""
    relation = ""
    names: list[str] = []
    kinds: list[object] = []
    rows: list[list[str]] = []
    in_data = False
    with open(path, encoding="utf-8") as fh:
        for lineno, raw in enumerate(fh, 1):
            line = raw.strip()
            if not line or line.startswith("%"):
                continue
            if not in_data:
                low = line.lower()
                if low.startswith("@relation"):
                    relation = _unquote(line[len("@relation"):].strip())
                elif low.startswith("@attribute"):
                    rest = line[len("@attribute"):].strip()
                    if rest[0] in "'\"":
                        q = rest[0]
                        j = 1
                        while j < len(rest) and not (rest[j] == q and rest[j - 1] != "\\"):
                            j += 1
                        name, typ = _unquote(rest[: j + 1]), rest[j + 1:].strip()
                    else:
                        name, typ = rest.split(None, 1)
                    names.append(name)
                    if typ.startswith("{"):
                        kinds.append([_unquote(t) for t in _split_csv(typ.strip()[1:-1])])
                    elif typ.lower() in ("numeric", "real", "integer"):
                        kinds.append("numeric")
                    else:
                        raise ValueError(f"{path}:{lineno}: attribute {name!r}: unsupported type {typ!r}")
                elif low.startswith("@data"):
                    in_data = True
                continue
            rows.append(_split_csv(line))
    if not kinds or not isinstance(kinds[-1], list):
        raise ValueError(f"{path}: the last attribute must be nominal (the class)")
    if any(k != "numeric" for k in kinds[:-1]):
        raise ValueError(f"{path}: only numeric non-class attributes are supported")
    classes = kinds[-1]
    d = len(kinds) - 1
    n = len(rows)
    X = np.empty((n, d))
    y = np.empty(n, dtype=np.int64)
    w = np.ones(n)
    has_w = False
    lookup = {c: k for k, c in enumerate(classes)}
    for i, r in enumerate(rows):
        if len(r) == d + 2 and r[-1].startswith("{"):
            w[i] = float(r[-1][1:-1])
            has_w = True
            r = r[:-1]
        if len(r) != d + 1:
            raise ValueError(f"{path}: data row {i}: expected {d + 1} values, got {len(r)}")
        X[i] = [np.nan if v == "?" else float(v) for v in r[:-1]]
        y[i] = lookup[_unquote(r[-1])]
    return ArffData(X, y, names[:-1], list(classes), relation, w if has_w else None)
