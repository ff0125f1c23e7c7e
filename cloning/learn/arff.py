"""ARFF files for Weka: numeric attributes, a nominal class last, '?' for unknown (NaN).

Values are written with ``repr`` (shortest round-trip decimal), so Java's
``Double.parseDouble`` reads back exactly the same doubles. Optional instance weights use
Weka's ``{w}`` suffix. The file is written to a temporary name and renamed.

Reading (:func:`read_arff`): every malformed or unsupported input (an undeclared class
label, a value that is not a number, an unterminated quote, an ``@attribute`` without a
type, a bad sparse row, bytes that are not UTF-8 ...) raises :class:`ArffError` (a
ValueError) whose message starts with ``path:line:``. Numbers are decimal literals
(``1``, ``-0.5``, ``2.5e-3``); ``?`` is unknown; NaN and infinities are refused.

A missing class. Weka's ARFF loader accepts ``?`` in the class column: the instance is
read with a missing class value, and its classifiers (J48's ``buildClassifier`` calls
``Instances.deleteWithMissingClass``) do not learn from it. ``read_arff`` does the same:
such a row is kept with ``y = -1`` (``ArffData.missing_class``), and
``ArffData.labelled()`` drops those rows as Weka does before training. ``write_arff``
writes ``y = -1`` as ``?``.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from typing import NamedTuple, Sequence

import numpy as np

from emu_mjx.files import atomic_write

__all__ = ["write_arff", "read_arff", "ArffData", "ArffError"]

_SAFE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.\-]*$")


def _quote(name: str) -> str:
    if _SAFE.match(name):
        return name
    return "'" + name.replace("\\", "\\\\").replace("'", "\\'") + "'"


def write_arff(path, X, y, class_names: Sequence[str], feature_names: Sequence[str] | None = None,
               relation: str = "emu", sample_weight=None, class_attribute: str = "class",
               comments: Sequence[str] = ()) -> None:
    """Write X (n, d) float (NaN -> '?') and y (n,) int class ids (-1 = missing -> '?') to an
    ARFF file; each of ``comments`` becomes a ``%`` line at the top (Weka ignores them)."""
    X = np.asarray(X, dtype=np.float64)
    if X.ndim != 2:
        raise ValueError(f"X: expected shape (n, d), got {X.shape}")
    n, d = X.shape
    y = np.asarray(y)
    if y.shape != (n,):
        raise ValueError(f"y: expected shape ({n},), got {y.shape}")
    K = len(class_names)
    if n and (y.min() < -1 or y.max() >= K):
        raise ValueError(f"y: class ids must be in [0, {K}) (or -1 for a missing class)")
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
        row.append("?" if y[i] < 0 else cls[int(y[i])])
        s = ",".join(row)
        if sample_weight is not None:
            s += ",{" + repr(float(sample_weight[i])) + "}"
        lines.append(s)
    atomic_write(path, "\n".join(lines) + "\n")


@dataclass(frozen=True, eq=False)
class ArffData:
    """What :func:`read_arff` returns.

    X: (n, d) float64, NaN = unknown ('?'). y: (n,) int64 class index, -1 = a missing class
    ('?'). feature_names: d names. class_names: the class attribute's labels. relation: the
    @relation name. sample_weight: (n,) float64 Weka instance weights, None if no row has one.
    """

    X: np.ndarray
    y: np.ndarray
    feature_names: list
    class_names: list
    relation: str
    sample_weight: np.ndarray | None

    @property
    def missing_class(self) -> np.ndarray:
        """(n,) bool: rows whose class is '?'."""
        return self.y < 0

    def labelled(self) -> "ArffData":
        """The rows with a class, as Weka's classifiers train (``Instances.deleteWithMissingClass``)."""
        keep = ~self.missing_class
        w = None if self.sample_weight is None else self.sample_weight[keep]
        return ArffData(self.X[keep], self.y[keep], self.feature_names, self.class_names, self.relation, w)


class ArffError(ValueError):
    """A malformed or unsupported ARFF file; the message starts with ``path:line:``."""


# A value: a quoted string (backslash escapes), a brace or comma, a comment (to the end of
# the line), a word, or a quote that never closes.
_TOKEN = re.compile(r"""\s*(?:(?P<quoted>'(?:[^'\\]|\\.)*'|"(?:[^"\\]|\\.)*")|(?P<punct>[{},])|(?P<comment>%.*)"""
                    r"""|(?P<word>[^\s{},'"%]+)|(?P<open>['"].*))""")
_WORDS = re.compile(r"""[^{},'"%]*""")  # a line of words and blanks only
_NUMBER = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?")


class _Tok(NamedTuple):
    text: str  # unquoted
    kind: str  # "word", "quoted" or "punct"


def _tokens(line: str, where: str) -> list[_Tok]:
    """The tokens of one line (after a '%' nothing counts); ArffError for an open quote."""
    if _WORDS.fullmatch(line):  # words only (most header lines): what the pattern below finds, at C speed
        return [_Tok(w, "word") for w in line.split()]
    out, pos, end = [], 0, len(line.rstrip())  # the end once: testing the rest each token was quadratic
    while pos < end:
        m = _TOKEN.match(line, pos)
        if m.group("open") is not None:
            raise ArffError(f"{where}: unterminated quote: {m.group('open').strip()[:40]!r}")
        if m.group("comment") is not None:
            break
        if m.group("quoted") is not None:
            out.append(_Tok(re.sub(r"\\(.)", r"\1", m.group("quoted")[1:-1]), "quoted"))
        else:
            out.append(_Tok(m.group("punct") or m.group("word"), "punct" if m.group("punct") else "word"))
        pos = m.end()
    return out


def _split(tokens: list[_Tok]) -> list[list[_Tok]]:
    """Tokens between commas."""
    groups, cur = [], []
    for t in tokens:
        if t == _Tok(",", "punct"):
            groups.append(cur)
            cur = []
        else:
            cur.append(t)
    return groups + [cur]


class _Header:
    """What the lines before @data declare."""

    def __init__(self):
        self.relation = ""
        self.names: list[str] = []
        self.kinds: list[object] = []  # "numeric" or the list of nominal labels
        self.lookup: dict[str, int] = {}
        self._declared: set[str] = set()  # the names, for the duplicate check (a list search was quadratic)

    def line(self, tokens: list[_Tok], where: str) -> bool:
        """Read one header line; True at @data (then the header is complete and checked)."""
        head = tokens[0].text.lower() if tokens[0].kind == "word" else ""
        if head == "@relation":
            if len(tokens) != 2 or tokens[1].kind == "punct":
                raise ArffError(f"{where}: @relation: expected one name")
            self.relation = tokens[1].text
        elif head == "@attribute":
            self._attribute(tokens[1:], where)
        elif head == "@data":
            if len(tokens) != 1:
                raise ArffError(f"{where}: @data: expected nothing after it on its line")
            self._check(where)
            return True
        else:
            raise ArffError(f"{where}: expected @relation, @attribute or @data, got {tokens[0].text[:40]!r}")
        return False

    def _attribute(self, rest: list[_Tok], where: str) -> None:
        if not rest or rest[0].kind == "punct":
            raise ArffError(f"{where}: @attribute: expected a name and a type")
        name = rest[0].text
        if len(rest) == 1:
            raise ArffError(f"{where}: attribute {name!r}: no type (expected numeric, real, integer or {{labels}})")
        if name in self._declared:
            raise ArffError(f"{where}: attribute {name!r} is declared twice")
        typ = rest[1:]
        if typ[0] == _Tok("{", "punct"):
            if typ[-1] != _Tok("}", "punct"):
                raise ArffError(f"{where}: attribute {name!r}: nominal labels must end with '}}'")
            groups = _split(typ[1:-1])
            if any(len(g) != 1 or g[0].kind == "punct" for g in groups):
                raise ArffError(f"{where}: attribute {name!r}: expected labels separated by commas inside {{ }}")
            labels = [g[0].text for g in groups]
            if len(set(labels)) != len(labels):
                raise ArffError(f"{where}: attribute {name!r}: a label is declared twice")
            kind: object = labels
        elif len(typ) == 1 and typ[0].kind == "word" and typ[0].text.lower() in ("numeric", "real", "integer"):
            kind = "numeric"
        else:
            raise ArffError(f"{where}: attribute {name!r}: unsupported type {' '.join(t.text for t in typ)[:60]!r} "
                            "(this reader takes numeric attributes and a nominal class)")
        self.names.append(name)
        self._declared.add(name)
        self.kinds.append(kind)

    def _check(self, where: str) -> None:
        if not self.kinds or not isinstance(self.kinds[-1], list):
            raise ArffError(f"{where}: the last attribute must be nominal (the class)")
        bad = [n for n, k in zip(self.names[:-1], self.kinds[:-1]) if k != "numeric"]
        if bad:
            raise ArffError(f"{where}: only numeric non-class attributes are supported, got nominal {bad[:5]}")
        self.lookup = {c: k for k, c in enumerate(self.kinds[-1])}


def _number(tok: _Tok, name: str, where: str) -> float:
    if tok.kind == "word" and tok.text == "?":
        return np.nan
    if not _NUMBER.fullmatch(tok.text):
        raise ArffError(f"{where}: attribute {name!r}: {tok.text[:40]!r} is not a number (or '?')")
    v = float(tok.text)
    if not np.isfinite(v):
        raise ArffError(f"{where}: attribute {name!r}: {tok.text[:40]!r} is not a finite number")
    return v


def _weight(group: list[_Tok], where: str) -> float:
    """``{w}``: a finite weight >= 0."""
    if len(group) != 3 or group[0] != _Tok("{", "punct") or group[2] != _Tok("}", "punct"):
        raise ArffError(f"{where}: expected an instance weight {{w}} after the values")
    w = _number(group[1], "instance weight", where)
    if not w >= 0:
        raise ArffError(f"{where}: instance weight {group[1].text!r}: expected a finite number >= 0")
    return w


def _sparse(tokens: list[_Tok], h: _Header, where: str) -> tuple[list[_Tok], list[_Tok]]:
    """A sparse row ``{i v, j w, ...}`` -> (all values, the weight group or []). An index
    left out is 0 (numeric) or the first label (nominal), as in Weka."""
    if _Tok("}", "punct") not in tokens:
        raise ArffError(f"{where}: sparse row: '{{' without '}}'")
    close = tokens.index(_Tok("}", "punct"))
    values = [_Tok("0", "word")] * (len(h.kinds) - 1) + [_Tok(h.kinds[-1][0], "quoted")]
    last = -1
    for entry in (_split(tokens[1:close]) if close > 1 else []):
        if len(entry) != 2 or entry[0].kind != "word" or not entry[0].text.isdigit() or entry[1].kind == "punct":
            raise ArffError(f"{where}: sparse row: expected 'index value' pairs, got "
                            f"{' '.join(t.text for t in entry)[:40]!r}")
        i = int(entry[0].text)
        if not last < i < len(values):
            raise ArffError(f"{where}: sparse row: index {i}: expected increasing indices in [0, {len(values)})")
        values[i], last = entry[1], i
    rest = tokens[close + 1:]
    if rest and rest[0] != _Tok(",", "punct"):
        raise ArffError(f"{where}: sparse row: unexpected {rest[0].text[:40]!r} after '}}'")
    return values, rest[1:]


def _row(tokens: list[_Tok], h: _Header, where: str) -> tuple[list[float], int, float | None]:
    """One data row -> (numeric values, class index or -1 for '?', weight or None)."""
    n = len(h.kinds)
    if tokens[0] == _Tok("{", "punct"):
        values, wgroup = _sparse(tokens, h, where)
    else:
        groups = _split(tokens)
        wgroup = groups.pop() if len(groups) == n + 1 and groups[-1][:1] == [_Tok("{", "punct")] else []
        if len(groups) != n:
            raise ArffError(f"{where}: expected {n} values, got {len(groups)}")
        for j, g in enumerate(groups):
            if len(g) != 1 or g[0].kind == "punct":
                raise ArffError(f"{where}: value {j + 1} ({h.names[j]!r}): expected one value, got "
                                f"{' '.join(t.text for t in g)[:40]!r}")
        values = [g[0] for g in groups]
    x = [_number(t, name, where) for t, name in zip(values[:-1], h.names)]
    return x, _class_index(values[-1], h, where), (_weight(wgroup, where) if wgroup else None)


def _class_index(c: _Tok, h: _Header, where: str) -> int:
    """The class value's label index, -1 for an unquoted '?'; ArffError for an undeclared label."""
    if c.kind == "word" and c.text == "?":
        return -1
    if c.text not in h.lookup:
        raise ArffError(f"{where}: class {c.text[:40]!r} is not one of the declared labels {h.kinds[-1][:10]}")
    return h.lookup[c.text]


_PLAIN = re.compile(r"[^'\"{}%]*")  # a data line that needs no tokeniser: no quotes, braces or comment
_BLANK_INSIDE = re.compile(r"\S\s+\S")
_VALUE = re.compile(rf"\?|{_NUMBER.pattern}")  # a numeric attribute's value: a number or '?' (missing)


def _plain_row(text: str, h: _Header, where: str) -> tuple[list[float], int, None] | None:
    """A dense row without quotes, braces or comment read by ``str.split`` and numpy's
    number parser (C speed; a 10^6-value line in about 0.4 s), or None where the tokeniser
    must read it (then its errors are the ones `_row` gives): the same values, class and
    refusals as `_row`."""
    if not _PLAIN.fullmatch(text):
        return None
    values = [v.strip() for v in text.split(",")]
    if len(values) != len(h.kinds):
        raise ArffError(f"{where}: expected {len(h.kinds)} values, got {len(values)}")
    if any(not v or _BLANK_INSIDE.search(v) for v in values):
        return None  # an empty value or two words in one: the tokeniser's messages
    nums = values[:-1]
    x = None
    if all(map(_VALUE.fullmatch, nums)):  # numbers and '?' only: numpy parses them at C speed
        x = np.array(["nan" if v == "?" else v for v in nums]).astype(np.float64)
    if x is None or np.isinf(x).any():  # `_number` names the value it refuses
        x = [_number(_Tok(v, "word"), name, where) for v, name in zip(nums, h.names)]
    return x, _class_index(_Tok(values[-1], "word"), h, where), None


def _lines(path: str):
    """(line number, text) of each line; ArffError for bytes that are not UTF-8."""
    with open(path, "rb") as fh:
        for lineno, raw in enumerate(fh, 1):
            try:
                yield lineno, raw.decode("utf-8")
            except UnicodeDecodeError as e:
                raise ArffError(f"{path}:{lineno}: not UTF-8 text ({e.reason} at byte {e.start})") from None


def read_arff(path) -> ArffData:
    """Read an ARFF file of numeric attributes and one nominal class attribute (last).

    Dense rows, sparse rows (``{index value, ...}``), instance weights (``{w}``), quoted
    names and labels and ``%`` comments are read as Weka reads them; a ``?`` class is a
    missing class (y = -1; see the module docstring). Every malformed or unsupported input
    raises :class:`ArffError` naming the file and the line; a file that cannot be opened
    raises OSError.
    """
    path = os.fspath(path)
    h, in_data, lineno = _Header(), False, 0
    X, y, w = [], [], []
    for lineno, text in _lines(path):
        where = f"{path}:{lineno}"
        plain = _plain_row(text, h, where) if in_data and text.strip() else None
        if plain is not None:
            X.append(plain[0]), y.append(plain[1]), w.append(None)
            continue
        tokens = _tokens(text, where)
        if not tokens:
            continue
        if not in_data:
            in_data = h.line(tokens, where)
            continue
        x, k, weight = _row(tokens, h, where)
        X.append(x), y.append(k), w.append(weight)
    if not in_data:
        raise ArffError(f"{path}:{lineno}: no @data section (the file ends in its header)")
    d = len(h.kinds) - 1
    has_w = any(v is not None for v in w)
    return ArffData(np.array(X, dtype=np.float64).reshape(len(X), d), np.array(y, dtype=np.int64),
                    h.names[:-1], list(h.kinds[-1]), h.relation,
                    np.array([1.0 if v is None else v for v in w]) if has_w else None)
