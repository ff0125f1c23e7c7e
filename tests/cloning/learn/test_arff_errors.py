"""The ARFF reader names the file and the line of every error (`ArffError`), reads sparse rows
and a '?' class as Weka does (checked against Weka 3.8.7's J48 where java is on PATH), and,
fuzzed with hypothesis, reads any text either into an `ArffData` or raises `ArffError`."""

import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloning.core.tree import num_leaves, num_nodes, predict_proba
from cloning.learn.arff import ArffData, ArffError, read_arff, write_arff
from cloning.learn.j48 import fit_j48

ROOT = Path(__file__).resolve().parents[3]
HEAD = "@relation r\n@attribute a numeric\n@attribute 'b c' numeric\n@attribute class {x, 'y z', w}\n@data\n"


def _file(tmp_path, text, name="d.arff"):
    p = tmp_path / name
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return p


@pytest.mark.parametrize("text, line, message", [
    (HEAD + "1,2,x\n1,2,v\n", 7, r"class 'v' is not one of the declared labels \['x', 'y z', 'w'\]"),
    (HEAD + "1,abc,x\n", 6, r"attribute 'b c': 'abc' is not a number \(or '\?'\)"),
    (HEAD + "1,1_000,x\n", 6, "'1_000' is not a number"),
    (HEAD + "1,inf,x\n", 6, "'inf' is not a number"),
    (HEAD + "1,1e999,x\n", 6, "'1e999' is not a finite number"),
    (HEAD + "1,2,'y z\n", 6, "unterminated quote"),
    ("@relation 'r\n", 1, "unterminated quote"),
    ("@relation r\n@attribute a\n", 2, r"attribute 'a': no type"),
    ("@relation r\n@attribute\n", 2, "@attribute: expected a name and a type"),
    ("@relation r\n@attribute a string\n", 2, "attribute 'a': unsupported type 'string'"),
    ("@relation r\n@attribute a numeric\n@attribute a numeric\n", 3, "attribute 'a' is declared twice"),
    ("@relation r\n@attribute c {x, y\n", 2, r"nominal labels must end with '\}'"),
    ("@relation r\n@attribute c {x, x}\n", 2, "a label is declared twice"),
    ("@relation r\n@attribute c {}\n", 2, "expected labels separated by commas"),
    ("@relation r\n@attribute c {x,y}\n@attribute a numeric\n@data\n", 4, "the last attribute must be nominal"),
    ("@relation r\n@attribute n {p,q}\n@attribute c {x,y}\n@data\n", 4, "only numeric non-class attributes"),
    ("@relation r\n@attribute a numeric\n@attribute c {x}\n", 3, "no @data section"),
    ("@relation r\n@foo bar\n", 2, "expected @relation, @attribute or @data, got '@foo'"),
    ("1,2,x\n", 1, "expected @relation, @attribute or @data"),
    (HEAD + "1,2\n", 6, "expected 3 values, got 2"),
    (HEAD + "1,,x\n", 6, r"value 2 \('b c'\): expected one value, got ''"),
    (HEAD + "1 2,3,x\n", 6, r"value 1 \('a'\): expected one value, got '1 2'"),
    (HEAD + "1,2,x,{-1}\n", 6, "instance weight '-1': expected a finite number >= 0"),
    (HEAD + "1,2,x,{a}\n", 6, "attribute 'instance weight': 'a' is not a number"),
    (HEAD + "{0 1, 5 x}\n", 6, r"sparse row: index 5: expected increasing indices in \[0, 3\)"),
    (HEAD + "{1 1, 0 2}\n", 6, "sparse row: index 0: expected increasing indices"),
    (HEAD + "{0 1, 2\n", 6, r"sparse row: '\{' without '\}'"),
    (HEAD + "{0}\n", 6, "sparse row: expected 'index value' pairs, got '0'"),
    (HEAD + "{0 1} 2\n", 6, r"sparse row: unexpected '2' after '\}'"),
    (HEAD + "@data\n", 6, "expected 3 values, got 1"),
    (b"@relation r\n@attribute a numeric\n\xff\xfe\n", 3, "not UTF-8 text"),
])
def test_every_reader_error_names_file_and_line(tmp_path, text, line, message):
    p = _file(tmp_path, text)
    with pytest.raises(ArffError, match=message) as e:
        read_arff(p)
    assert str(e.value).startswith(f"{p}:{line}: "), str(e.value)
    assert isinstance(e.value, ValueError) and "\n" not in str(e.value)


def test_a_missing_class_is_kept_as_minus_one_and_dropped_for_training(tmp_path):
    p = _file(tmp_path, HEAD + "% a comment line\n1,2,x\n3,?,? % a missing class\n5,6,'y z',{2.5}\n?,8,w\n")
    d = read_arff(p)
    np.testing.assert_array_equal(d.y, [0, -1, 1, 2])
    np.testing.assert_array_equal(d.missing_class, [False, True, False, False])
    assert np.isnan(d.X[1, 1]) and np.isnan(d.X[3, 0]) and d.X[2, 1] == 6.0
    np.testing.assert_array_equal(d.sample_weight, [1.0, 1.0, 2.5, 1.0])
    lab = d.labelled()
    np.testing.assert_array_equal(lab.y, [0, 1, 2])
    np.testing.assert_array_equal(lab.sample_weight, [1.0, 2.5, 1.0])
    np.testing.assert_array_equal(np.isnan(lab.X), np.isnan(d.X[[0, 2, 3]]))
    q = tmp_path / "back.arff"  # the writer writes a missing class back as '?'
    write_arff(q, d.X, d.y, d.class_names, d.feature_names, relation=d.relation, sample_weight=d.sample_weight)
    back = read_arff(q)
    np.testing.assert_array_equal(back.y, d.y)
    np.testing.assert_array_equal(np.nan_to_num(back.X, nan=-7), np.nan_to_num(d.X, nan=-7))


def test_a_quoted_question_mark_is_a_label_not_a_missing_class(tmp_path):
    p = _file(tmp_path, "@relation r\n@attribute a numeric\n@attribute c {'?', x}\n@data\n1,'?'\n2,?\n3,x\n")
    np.testing.assert_array_equal(read_arff(p).y, [0, -1, 1])


def test_sparse_rows_read_as_weka_reads_them(tmp_path):
    """An index left out is 0 for a numeric attribute and the first label for the class."""
    p = _file(tmp_path, HEAD + "{1 2.5, 2 'y z'}\n{}\n{0 ?, 2 w},{3}\n1,2,x\n")
    d = read_arff(p)
    np.testing.assert_array_equal(np.nan_to_num(d.X, nan=-1), [[0, 2.5], [0, 0], [-1, 0], [1, 2]])
    np.testing.assert_array_equal(d.y, [1, 0, 2, 0])
    np.testing.assert_array_equal(d.sample_weight, [1, 1, 3, 1])


@pytest.fixture(scope="module")
def weka():
    if shutil.which("java") is None or shutil.which("mvn") is None:
        pytest.skip("java and mvn are needed to fetch and run Weka 3.8.7 (not on PATH)")
    sys.path.insert(0, str(ROOT / "tools" / "weka"))
    import weka_j48

    weka_j48.weka_classpath()
    return weka_j48


def test_weka_reads_missing_classes_and_sparse_rows_as_this_reader(weka, tmp_path):
    """Weka's J48 trained on a file with '?' classes and sparse rows gives the tree our J48
    gives on read_arff(...).labelled(): same size, same distributions on a test file."""
    rng = np.random.default_rng(3)
    n = 300
    X = np.round(rng.normal(size=(n, 4)) * 2) / 2
    X[rng.random(X.shape) < 0.4] = 0.0  # zeros: left out of the sparse rows
    X[rng.random(X.shape) < 0.05] = np.nan
    y = (np.nan_to_num(X[:, 0]) + np.nan_to_num(X[:, 1]) > 0).astype(int) + (np.nan_to_num(X[:, 2]) > 0.5)
    y[rng.random(n) < 0.15] = -1
    cn = ["c0", "c1", "c2"]
    lines = ["@relation t"] + [f"@attribute x{j} numeric" for j in range(4)] + ["@attribute class {c0,c1,c2}", "@data"]
    for i in range(n):
        entries = [f"{j} {'?' if np.isnan(v) else repr(float(v))}" for j, v in enumerate(X[i]) if v != 0]
        if y[i] != 0:
            entries.append(f"4 {'?' if y[i] < 0 else cn[y[i]]}")
        lines.append("{" + ", ".join(entries) + "}" if i % 2 else
                     ",".join(["?" if np.isnan(v) else repr(float(v)) for v in X[i]] + ["?" if y[i] < 0 else cn[y[i]]]))
    train = _file(tmp_path, "\n".join(lines) + "\n", "train.arff")
    Xte = np.round(rng.normal(size=(60, 4)) * 2) / 2
    write_arff(tmp_path / "test.arff", Xte, np.zeros(60, int), cn)
    d = read_arff(train)
    np.testing.assert_array_equal(d.y, y)
    np.testing.assert_array_equal(np.isnan(d.X), np.isnan(X))
    lab = d.labelled()
    assert len(lab.y) == int((y >= 0).sum()) < n
    r = weka.run_j48(train, tmp_path / "test.arff")
    t = fit_j48(lab.X, lab.y, 3, class_names=cn)
    assert (num_leaves(t), num_nodes(t)) == (r["n_leaves"], r["size"])
    np.testing.assert_allclose(predict_proba(t, Xte), np.asarray(r["dist"]), atol=1e-9)


# --------------------------------------------------------------------------- fuzzing

FUZZ = settings(max_examples=150, deadline=None, database=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
NAMES = st.text(st.characters(blacklist_categories=("Cc", "Cs")), min_size=1, max_size=6)  # no newlines, encodable
PIECES = st.sampled_from(["@relation", "@attribute", "@data", "numeric", "real", "string", "{", "}", ",", "'", '"',
                          "\\", "%", "?", " ", "\n", "x", "'y z'", "1", "-2.5e3", "1e999", "nan", "{0 1}", "\xff"])


@st.composite
def arff_texts(draw):
    """A valid file (random data, quoted names, weights, missing values and classes) with a
    few pieces inserted, deleted or replaced; or pieces of ARFF syntax strung together."""
    if draw(st.booleans()):
        return "".join(draw(st.lists(PIECES | st.text(max_size=4), max_size=40)))
    n, dcols = draw(st.integers(0, 6)), draw(st.integers(1, 3))
    X = np.array(draw(st.lists(st.lists(st.floats(allow_nan=True, allow_infinity=False) | st.just(math.nan),
                                        min_size=dcols, max_size=dcols), min_size=n, max_size=n)), float)
    X = X.reshape(n, dcols)
    y = np.array(draw(st.lists(st.integers(-1, 2), min_size=n, max_size=n)), int)
    names = draw(st.lists(NAMES, min_size=dcols, max_size=dcols, unique=True))
    with tempfile.TemporaryDirectory() as tmp:
        write_arff(Path(tmp) / "v.arff", X, y, ["a", "b c", "?"], names,
                   sample_weight=np.ones(n) * 2 if draw(st.booleans()) else None)
        text = (Path(tmp) / "v.arff").read_text()
    for _ in range(draw(st.integers(0, 3))):
        i = draw(st.integers(0, len(text)))
        j = draw(st.integers(i, min(len(text), i + 4)))
        text = text[:i] + draw(PIECES | st.just("")) + text[j:]
    return text


def test_fuzzed_arff_text_reads_or_raises_arff_error(tmp_path_factory):
    p = tmp_path_factory.mktemp("fuzz_arff") / "f.arff"
    seen = {"read": 0, "refused": 0}

    @FUZZ
    @given(text=arff_texts())
    def check(text):
        p.write_bytes(text.encode("utf-8", "surrogatepass"))
        try:
            d = read_arff(p)
        except ArffError as e:
            assert str(e).startswith(f"{p}:") and "\n" not in str(e)
            seen["refused"] += 1
            return
        seen["read"] += 1
        assert isinstance(d, ArffData) and d.X.shape == (len(d.y), len(d.feature_names))
        assert d.X.dtype == np.float64 and not np.isinf(d.X).any()
        assert np.all((d.y >= -1) & (d.y < len(d.class_names)))
        assert d.sample_weight is None or (d.sample_weight.shape == d.y.shape and np.all(d.sample_weight >= 0))

    check()
    assert seen["read"] > 20 and seen["refused"] > 20, seen


@settings(FUZZ, max_examples=60)
@given(X=st.lists(st.lists(st.floats(allow_infinity=False), min_size=2, max_size=2), max_size=8),
       classes=st.lists(NAMES, min_size=1, max_size=4, unique=True), data=st.data())
def test_fuzzed_files_of_the_writer_read_back_exactly(tmp_path_factory, X, classes, data):
    X = np.array(X, float).reshape(len(X), 2)
    y = np.array(data.draw(st.lists(st.integers(-1, len(classes) - 1), min_size=len(X), max_size=len(X))), int)
    names = data.draw(st.lists(NAMES, min_size=2, max_size=2, unique=True))
    p = tmp_path_factory.mktemp("rt") / "w.arff"
    write_arff(p, X, y, classes, names, relation=data.draw(NAMES))
    d = read_arff(p)
    assert d.feature_names == names and d.class_names == classes
    np.testing.assert_array_equal(d.y, y)
    np.testing.assert_array_equal(np.isnan(d.X), np.isnan(X))
    np.testing.assert_array_equal(d.X[~np.isnan(X)], X[~np.isnan(X)])


def test_a_long_data_line_with_spaces_and_a_comment_reads_every_value(tmp_path):
    """The tokeniser walks a line once (it once re-tested the rest of the line for every
    token: quadratic, minutes for 10^6 values; benchmarks/arff_reader.py): values padded
    by spaces and tabs, a trailing comment and trailing blanks read as Weka does."""
    n = 20_000
    p = tmp_path / "long.arff"
    p.write_text("@relation r\n" + "".join(f"@attribute a{i} numeric\n" for i in range(n))
                 + "@attribute c {x,y}\n@data\n" + ", \t".join(f"{i}" for i in range(n)) + " ,y  % note \t \n")
    d = read_arff(str(p))
    assert d.X.shape == (1, n) and d.X[0].tolist() == list(range(n)) and d.y.tolist() == [1]


def test_a_plain_line_parsed_by_numpy_gives_the_tokenisers_values_and_refusals(tmp_path):
    """A dense line without quotes, braces or comment is parsed by numpy (`_plain_row`); the
    same line with a trailing comment goes through the tokeniser: every number format and
    '?' read alike, and a value past float's range refused with the tokeniser's message."""
    values = ["0", "-1.5", "+.25", "3.", "1e-3", "-2E+2", "?", "12345678901234567890", "7.0e0"]
    header = "@relation r\n" + "".join(f"@attribute a{i} numeric\n" for i in range(len(values)))
    header += "@attribute c {x,y}\n@data\n"
    plain, commented = tmp_path / "plain.arff", tmp_path / "commented.arff"
    plain.write_text(header + ",".join(values) + ",x\n")
    commented.write_text(header + ",".join(values) + ",x % the tokeniser's path\n")
    a, b = read_arff(str(plain)), read_arff(str(commented))
    np.testing.assert_array_equal(a.X, b.X)  # NaN where '?', bit for bit elsewhere
    assert np.isnan(a.X[0, 6]) and a.X[0, 1] == -1.5 and a.y.tolist() == b.y.tolist() == [0]
    for p, end in ((plain, ",x\n"), (commented, ",x % c\n")):
        p.write_text(header + ",".join(values[:-1] + ["1e999"]) + end)
        with pytest.raises(ArffError, match=r"a8.*'1e999' is not a finite number"):
            read_arff(str(p))
