"""Terrain specifications: :class:`TerrainSpec`, the :class:`Corridor`, the registry of
terrain kinds and the bounds every spec is checked against.

A :class:`TerrainSpec` is a JSON round-trippable description of a terrain; building one
into blocks is `emu_mjx.terrain.build_terrain`. What a spec of each kind means (its
checks, its block heights, how a random set of such specs is drawn) is a
:class:`TerrainKind` in the registry :data:`TERRAIN_KINDS`; the built-in kinds ("flat",
"stepfield", "irregular", "sequence", "grid") are registered by `emu_mjx.stepfields`,
which the package imports, and a new kind is one :func:`register_terrain_kind` call
(docs/extending.md, "A new terrain kind").

Bounds
------
A spec is refused (ValueError naming the field) before anything is allocated when the
terrain it describes would exceed these (module constants): block width in
[``MIN_BLOCK_WIDTH``, ``MAX_BLOCK_WIDTH``] = [1 mm, 10 m]; the built grid, flat ends
included, at most ``MAX_BLOCKS`` (1,000,000) blocks and ``MAX_EXTENT`` (1000 m) along x
and along y; block heights finite, in [0, ``MAX_HEIGHT``] = [0, 10 m] (random fields:
``height_unit`` x the highest level); ``levels`` and ``pattern_level`` at most
``MAX_LEVELS`` (10,000); seeds at most ``MAX_SEED`` (2**63 - 1, an int64 column). A height
grid holds real numbers only: a floating-point array (float16/32/64), or lists of JSON /
Python numbers; bool, integer, complex, string, object and datetime arrays are refused (an
integer array is more likely pixel values or millimetres than metres). Grid files have
their own bounds (`emu_mjx.height_files`); ``Terrain.height_grid`` makes at most
``MAX_SENSED_CELLS`` (10**8) cells.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import numpy as np

PATTERNS = ("rails", "pillars", "steps", "ramp", "diagonal")

# Bounds (module docstring, "Bounds").
MIN_BLOCK_WIDTH = 0.001  # m
MAX_BLOCK_WIDTH = 10.0  # m
MAX_BLOCKS = 1_000_000  # blocks of a built grid, flat ends included
MAX_EXTENT = 1000.0  # m, a built grid's length and its width
MAX_HEIGHT = 10.0  # m
MAX_LEVELS = 10_000
MAX_SEED = 2**63 - 1
MAX_SEQUENCES = 1_000_000  # random_sequence_specs(n), draw_terrain_specs(name, n)
MAX_SENSED_CELLS = 10**8  # Terrain.height_grid

# Tolerance, in blocks, for deciding which block a world coordinate falls in and
# whether lengths are whole multiples of the block width (0.3 / 0.1 = 2.999...).
EPS = 1e-9
MULTIPLE_TOL = 1e-6


# --------------------------------------------------------------------------------------
# The registry of terrain kinds
# --------------------------------------------------------------------------------------

Draw = Callable[[int, int], "tuple[TerrainSpec, ...]"]


@dataclass(frozen=True, eq=False)
class TerrainKind:
    """What a spec of one kind means: its checks, its blocks and its random sets.

    Attributes:
        name: the spec's ``kind`` (``TerrainSpec.kind``), the registry's key.
        check: ``check(spec)`` validates the fields this kind uses and normalises them
            (``object.__setattr__`` on the frozen spec; e.g. "grid" derives nx, ny from
            its heights); ValueError naming the field. It runs inside
            ``TerrainSpec.__post_init__`` after the checks every kind shares (kind, flat
            ends, seed, ``height_unit`` / ``levels`` / ``pattern`` / ``pattern_level``)
            and before the layout bound (``MAX_BLOCKS``, ``MAX_EXTENT``).
        blocks: ``blocks(spec) -> (spec.ny, spec.nx) float64`` block heights in m of one
            field, without flat ends (`emu_mjx.terrain.field_blocks`); None for a kind
            that is not a field but is laid out from ``spec.fields`` ("sequence"). A kind
            with blocks may be a sequence's field.
        height_bound: ``height_bound(spec) -> float``, m: the highest block a spec of
            this kind builds (its declared bound, at most ``MAX_HEIGHT``).
        draws: the named random sets of this kind: name -> ``draw(n, seed)``, n specs of
            this kind from one seed, entry i not depending on n (``search.batch.
            terrain_specs`` and ``emu instruct --terrain-kind`` take the name). The kind's
            own name is its default set; names are unique over the registry.
        patterns: the values ``spec.pattern`` may hold for this kind.
        random: whether its draws differ from seed to seed (False: every spec drawn is the
            same terrain, as for "flat").
    """

    name: str
    check: Callable[["TerrainSpec"], None]
    blocks: Callable[["TerrainSpec"], np.ndarray] | None
    height_bound: Callable[["TerrainSpec"], float]
    draws: Mapping[str, Draw]
    patterns: tuple[str, ...] = ("",) + PATTERNS
    random: bool = True

    @property
    def is_field(self) -> bool:
        """Whether a spec of this kind may be one of a sequence's fields."""
        return self.blocks is not None


TERRAIN_KINDS: dict[str, TerrainKind] = {}
"""Every registered kind by name, in registration order (`register_terrain_kind`)."""


def register_terrain_kind(kind: TerrainKind) -> TerrainKind:
    """Add a kind to :data:`TERRAIN_KINDS` (specs of it validate, build and are drawn).

    Raises ValueError if its name, or one of its draws' names, is taken already.
    Returns the kind, so that a module can write ``BARS = register_terrain_kind(...)``.
    """
    if not isinstance(kind, TerrainKind):
        raise ValueError(f"register_terrain_kind: expected a TerrainKind, got {type(kind).__name__}")
    if kind.name in TERRAIN_KINDS:
        raise ValueError(f"register_terrain_kind: the kind {kind.name!r} is registered already")
    if kind.name not in kind.draws:
        raise ValueError(f"register_terrain_kind: kind {kind.name!r} needs a draw of its own name, "
                         f"got draws {sorted(kind.draws)}")
    taken = sorted(set(kind.draws) & set(draw_names()))
    if taken:
        raise ValueError(f"register_terrain_kind: draw name(s) {taken} of kind {kind.name!r} are taken already")
    TERRAIN_KINDS[kind.name] = kind
    return kind


def unregister_terrain_kind(name: str) -> TerrainKind:
    """Remove a kind from :data:`TERRAIN_KINDS` (KeyError if absent); returns it."""
    return TERRAIN_KINDS.pop(name)


def kind_names() -> tuple[str, ...]:
    """The registered kinds' names, in registration order."""
    return tuple(TERRAIN_KINDS)


def field_kind_names() -> tuple[str, ...]:
    """The registered kinds a sequence's field may have (those with blocks)."""
    return tuple(name for name, k in TERRAIN_KINDS.items() if k.is_field)


def draw_names() -> tuple[str, ...]:
    """Every registered kind's random sets' names (``TerrainKind.draws``), in order."""
    return tuple(name for k in TERRAIN_KINDS.values() for name in k.draws)


def draw_terrain_specs(name: str, n: int, seed: int) -> tuple["TerrainSpec", ...]:
    """The n specs of the random set ``name`` (a registered kind's draw) from ``seed``.

    Entry i does not depend on n. ValueError ("terrain_kind: ...") for an unknown name.
    """
    for k in TERRAIN_KINDS.values():
        if isinstance(name, str) and name in k.draws:
            return k.draws[name](n, seed)
    raise ValueError(f"terrain_kind: expected one of {draw_names()}, got {name!r}")


# --------------------------------------------------------------------------------------
# Corridor
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Corridor:
    """The navigation corridor: a band of world y that the robot must stay inside.

    Attributes:
        x_start: m, the start line (world x); it passes through the default start pose.
        x_end: m, the far end of the corridor (world x), where the task is complete.
        y_min: m, right-hand edge of the corridor (world y).
        y_max: m, left-hand edge of the corridor (world y).
    """

    x_start: float
    x_end: float
    y_min: float
    y_max: float

    def __post_init__(self) -> None:
        for name in ("x_start", "x_end", "y_min", "y_max"):
            v = getattr(self, name)
            check_finite(v, f"Corridor.{name}")
            object.__setattr__(self, name, float(v))
        if not self.y_min < self.y_max:
            raise ValueError(
                f"Corridor.y_min/y_max: expected y_min < y_max, got {self.y_min} and {self.y_max}"
            )
        if not self.x_start <= self.x_end:
            raise ValueError(
                f"Corridor.x_start/x_end: expected x_start <= x_end, "
                f"got {self.x_start} and {self.x_end}"
            )

    def contains(self, x: Any, y: Any) -> np.ndarray:
        """Whether positions are inside the corridor (numpy broadcasting).

        Only the y bounds count: leaving through a side (y outside [y_min, y_max],
        bounds inclusive) is the failure; being behind the start line or past the far
        end is not. ``x`` is accepted for symmetry and broadcast against ``y``.

        Args:
            x, y: m, world coordinates, any broadcastable shapes.
        Returns:
            bool array of the broadcast shape.
        """
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        inside = (y >= self.y_min) & (y <= self.y_max)
        return np.broadcast_to(inside, np.broadcast_shapes(x.shape, y.shape)).copy()

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Corridor":
        check_keys("Corridor", d, {f.name for f in dataclasses.fields(cls)})
        return cls(**d)


# --------------------------------------------------------------------------------------
# TerrainSpec
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TerrainSpec:
    """A description of a terrain, JSON round-trippable (``to_json`` / ``from_json``).

    One record for every kind; fields a kind does not use keep their defaults.

    Attributes:
        kind: a registered kind (:data:`TERRAIN_KINDS`): "flat" | "stepfield" |
            "irregular" | "sequence" | "grid" built in.
        block_width: m, side of one square block (for "grid": the cell size).
            For "sequence" it is derived from the fields.
        nx, ny: blocks along x and y of one field ("flat", "stepfield", "irregular").
            Derived from ``heights`` ("grid") or from the fields ("sequence": sum of nx).
        height_unit: m, the height step of the random blocks.
        levels: random block heights are ``height_unit * k``, k uniform in 0..levels-1.
        seed: seed of the random blocks (PCG64); for "sequence", the seed it was
            generated from (informational: the fields themselves are stored).
        pattern: the Irregular primary pattern, one of ``PATTERNS`` ("irregular" only).
        pattern_level: the primary pattern's top height in height units ("irregular").
        heights: ("grid" only) block heights, rows = y, columns = x, m, nested tuples.
        fields: ("sequence" only) the field specs laid end to end along +x.
        flat_before, flat_after: m of flat ground before and after the field(s),
            rounded up to whole blocks; ignored for a spec used as a sequence's field.

    Every value is checked against the bounds (module docstring, "Bounds") before
    anything is built: a spec whose grid would be too large, too wide or too high raises
    ValueError naming the field. The kind's own checks are its ``TerrainKind.check``.
    """

    kind: str
    block_width: float = 0.1
    nx: int = 11
    ny: int = 11
    height_unit: float = 0.02
    levels: int = 4
    seed: int = 0
    pattern: str = ""
    pattern_level: int = 4
    heights: tuple[tuple[float, ...], ...] = ()
    fields: tuple["TerrainSpec", ...] = ()
    flat_before: float = 1.0
    flat_after: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.kind, str) or self.kind not in TERRAIN_KINDS:
            raise ValueError(f"TerrainSpec.kind: expected one of {kind_names()}, got {self.kind!r:.60}")
        kind = TERRAIN_KINDS[self.kind]
        check_finite(self.flat_before, "TerrainSpec.flat_before", minimum=0.0, maximum=MAX_EXTENT)
        check_finite(self.flat_after, "TerrainSpec.flat_after", minimum=0.0, maximum=MAX_EXTENT)
        object.__setattr__(self, "flat_before", float(self.flat_before))
        object.__setattr__(self, "flat_after", float(self.flat_after))
        check_int(self.seed, "TerrainSpec.seed", minimum=0, maximum=MAX_SEED)
        self._check_random_settings(kind.patterns)
        kind.check(self)
        self._check_layout()

    def _check_random_settings(self, patterns: tuple[str, ...]) -> None:
        """height_unit, levels, pattern and pattern_level, which every kind carries (used or
        not), hold values of their type and range, so that any spec is JSON and means one thing."""
        check_finite(self.height_unit, "TerrainSpec.height_unit", positive=True, maximum=MAX_HEIGHT)
        object.__setattr__(self, "height_unit", float(self.height_unit))
        check_int(self.levels, "TerrainSpec.levels", minimum=1, maximum=MAX_LEVELS)
        check_int(self.pattern_level, "TerrainSpec.pattern_level", minimum=0, maximum=MAX_LEVELS)
        if not isinstance(self.pattern, str) or self.pattern not in patterns:
            raise ValueError(f"TerrainSpec.pattern: expected one of {patterns}, got {self.pattern!r:.60}")

    def _check_layout(self) -> None:
        """The built grid (flat ends included) within MAX_BLOCKS blocks and MAX_EXTENT m."""
        bw = self.block_width
        n_before = whole_blocks(self.flat_before, bw, "TerrainSpec.flat_before", round_up=True)
        n_after = whole_blocks(self.flat_after, bw, "TerrainSpec.flat_after", round_up=True)
        nx = n_before + self.nx + n_after
        if nx * self.ny > MAX_BLOCKS:
            raise ValueError(
                f"TerrainSpec.nx/ny: the built grid would have {nx} x {self.ny} = {nx * self.ny} blocks "
                f"(flat ends included); at most MAX_BLOCKS = {MAX_BLOCKS}"
            )
        if max(nx, self.ny) * bw > MAX_EXTENT:
            raise ValueError(
                f"TerrainSpec.nx/ny: the built grid would span {nx * bw:.6g} x {self.ny * bw:.6g} m "
                f"(flat ends included); at most MAX_EXTENT = {MAX_EXTENT} m a side"
            )

    # ---- JSON ----------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of JSON types (nested field specs as dicts, tuples as lists)."""
        d = dataclasses.asdict(self)
        d["heights"] = [list(r) for r in self.heights]
        d["fields"] = [f.to_dict() for f in self.fields]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "TerrainSpec":
        if not isinstance(d, dict):
            raise ValueError(f"TerrainSpec: expected a JSON object, got {type(d).__name__}")
        check_keys("TerrainSpec", d, {f.name for f in dataclasses.fields(cls)})
        if "kind" not in d:
            raise ValueError(f"TerrainSpec.kind: expected one of {kind_names()}, got no kind")
        d = dict(d)
        if "heights" in d:
            d["heights"] = as_height_rows(d["heights"], "TerrainSpec.heights", allow_empty=True)
        if "fields" in d:
            if not isinstance(d["fields"], (list, tuple)):
                raise ValueError("TerrainSpec.fields: expected a list of field specs")
            for n, f in enumerate(d["fields"]):  # one level only: a field is never a sequence
                if isinstance(f, dict) and f.get("fields"):
                    raise ValueError(f"TerrainSpec.fields[{n}].kind: expected one of {field_kind_names()} (a field "
                                     f"has no fields of its own), got {f.get('kind')!r:.60}")
            d["fields"] = tuple(cls.from_dict(f) for f in d["fields"])
        return cls(**d)

    def to_json(self, indent: int | None = None) -> str:
        return json.dumps(self.to_dict(), indent=indent, allow_nan=False)

    @classmethod
    def from_json(cls, s: str) -> "TerrainSpec":
        try:
            d = json.loads(s)
        except RecursionError:
            raise ValueError("TerrainSpec.from_json: expected JSON text, got JSON nested too deeply") from None
        except ValueError as e:  # JSONDecodeError; an integer of more than 4300 digits
            raise ValueError(f"TerrainSpec.from_json: expected JSON text, got invalid JSON ({e})") from None
        return cls.from_dict(d)


# --------------------------------------------------------------------------------------
# Checks a kind's ``check`` calls (each raises ValueError naming the field)
# --------------------------------------------------------------------------------------


def check_one_field(spec: TerrainSpec) -> None:
    """A single field: no ``fields`` of its own, and a block width within the bounds."""
    if spec.fields:
        raise ValueError(
            f"TerrainSpec.fields: only a 'sequence' has fields, got {len(spec.fields)} "
            f"for kind {spec.kind!r}"
        )
    check_finite(spec.block_width, "TerrainSpec.block_width", minimum=MIN_BLOCK_WIDTH, maximum=MAX_BLOCK_WIDTH)
    object.__setattr__(spec, "block_width", float(spec.block_width))


def check_block_counts(spec: TerrainSpec) -> None:
    """A field sized by ``nx`` x ``ny`` blocks (not by ``heights``, which only a grid has)."""
    if spec.heights:
        raise ValueError(
            f"TerrainSpec.heights: only a 'grid' has heights, got kind {spec.kind!r}"
        )
    check_int(spec.nx, "TerrainSpec.nx", minimum=1, maximum=MAX_BLOCKS)
    check_int(spec.ny, "TerrainSpec.ny", minimum=1, maximum=MAX_BLOCKS)


def check_top_height(spec: TerrainSpec, top_level: int) -> None:
    """A random field's highest block, ``height_unit`` x ``top_level``, within MAX_HEIGHT."""
    if spec.height_unit * top_level > MAX_HEIGHT:
        raise ValueError(
            f"TerrainSpec.height_unit/levels: the highest block would be {spec.height_unit} m x {top_level} = "
            f"{spec.height_unit * top_level:.6g} m; at most MAX_HEIGHT = {MAX_HEIGHT} m"
        )


# --------------------------------------------------------------------------------------
# Validation helpers
# --------------------------------------------------------------------------------------


def check_keys(name: str, d: dict[str, Any], allowed: set[str]) -> None:
    """ValueError naming ``name`` and the keys of ``d`` that are not in ``allowed``."""
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise ValueError(f"{name}: unknown field(s) {unknown}; expected some of {sorted(allowed)}")


def check_finite(v: Any, name: str, *, positive: bool = False, minimum: float | None = None,
                 maximum: float | None = None) -> None:
    """ValueError naming ``name`` unless ``v`` is a real (not bool), finite number within the bounds."""
    ok = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))
    if ok:
        try:
            ok = math.isfinite(float(v))
        except OverflowError:  # an integer beyond a double
            ok = False
    if ok and positive:
        ok = float(v) > 0
    if ok and minimum is not None:
        ok = float(v) >= minimum
    if ok and maximum is not None:
        ok = float(v) <= maximum
    if not ok:
        bounds = (["> 0"] if positive else []) + ([f">= {minimum}"] if minimum is not None else []) + (
            [f"<= {maximum}"] if maximum is not None else [])
        want = "a finite number" + (" " + " and ".join(bounds) if bounds else "")
        raise ValueError(f"{name}: expected {want} (m), got {v!r:.60}")


def check_int(v: Any, name: str, *, minimum: int, maximum: int | None = None) -> None:
    """ValueError naming ``name`` unless ``v`` is an integer (not bool) in [minimum, maximum]."""
    ok = isinstance(v, (int, np.integer)) and not isinstance(v, (bool, np.bool_)) and v >= minimum
    if not ok or (maximum is not None and v > maximum):
        want = f"an integer >= {minimum}" if maximum is None else f"an integer in [{minimum}, {maximum}]"
        raise ValueError(f"{name}: expected {want}, got {v!r:.60}")


def available_memory() -> int | None:
    """Bytes of memory a new allocation can have now: ``MemAvailable`` of /proc/meminfo
    (Linux), no more than a cgroup v2 limit leaves (``memory.max - memory.current``), else
    the free physical pages (``os.sysconf``); None where none of them says."""
    import os

    avail = None
    try:
        with open("/proc/meminfo") as f:
            avail = next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, ValueError, IndexError, StopIteration):
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        except (ValueError, OSError, AttributeError):
            pass
    try:
        with open("/sys/fs/cgroup/memory.max") as f, open("/sys/fs/cgroup/memory.current") as g:
            limit = f.read().strip()
            if limit != "max":
                left = int(limit) - int(g.read().strip())
                avail = left if avail is None else min(avail, left)
    except (OSError, ValueError):
        pass
    return avail


def size_text(n: float) -> str:
    """A byte count for people: "300 MiB", "2.8 TiB"."""
    for unit in ("B", "KiB", "MiB", "GiB", "TiB"):
        if abs(n) < 1024 or unit == "TiB":
            return f"{n:.3g} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024
    return f"{n:.3g} PiB"  # pragma: no cover


def check_memory(name: str, need: float, what: str) -> None:
    """ValueError naming ``name`` when ``need`` bytes (``what``: the estimate, for the
    message) are more than `available_memory` (nothing where the OS does not say)."""
    avail = available_memory()
    if avail is not None and need > avail:
        raise ValueError(f"{name}: {what} would need about {size_text(need)} of memory; "
                         f"{size_text(avail)} is available")


def whole_blocks(length: float, bw: float, name: str, *, round_up: bool = False) -> int:
    """Number of blocks of width ``bw`` m in ``length`` m (exact multiple unless round_up)."""
    if round_up:
        check_finite(length, name, minimum=0.0)
    ratio = float(length) / bw
    n = int(round(ratio))
    if abs(ratio - n) <= MULTIPLE_TOL * max(1.0, abs(ratio)):
        return n
    if round_up:
        return int(math.ceil(ratio))
    raise ValueError(f"{name}: expected a whole number of {bw} m blocks, got {length} m")


def check_heights_array(a: Any, name: str) -> np.ndarray:
    """A 2-D, non-empty grid of at most MAX_BLOCKS finite heights in [0, MAX_HEIGHT] m
    (float64); an array must be floating point. Else ValueError naming ``name``."""
    if isinstance(a, np.ndarray):
        if a.dtype.kind != "f":
            raise ValueError(f"{name}: expected real heights in m (a floating-point array), got dtype {a.dtype}")
        if a.size > MAX_BLOCKS:
            raise ValueError(f"{name}: expected at most MAX_BLOCKS = {MAX_BLOCKS} cells, got shape {a.shape}")
    try:
        with np.errstate(over="ignore"):  # float128 beyond float64: inf, refused below
            arr = np.asarray(a, dtype=np.float64)
    except (ValueError, TypeError, OverflowError) as e:
        raise ValueError(f"{name}: expected a rectangular 2-D grid of numbers (m), got {e}")
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D grid (rows = y, columns = x), got shape {arr.shape}")
    if arr.size == 0:
        raise ValueError(f"{name}: expected a non-empty grid, got shape {arr.shape}")
    if arr.size > MAX_BLOCKS:
        raise ValueError(f"{name}: expected at most MAX_BLOCKS = {MAX_BLOCKS} cells, got shape {arr.shape}")
    bad = ~np.isfinite(arr) | (arr < 0)
    if bad.any():
        r, c = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: expected finite heights >= 0 m, got {float(arr[r, c])!r} at row {r}, column {c}"
        )
    if (arr > MAX_HEIGHT).any():
        r, c = (int(v) for v in np.argwhere(arr > MAX_HEIGHT)[0])
        raise ValueError(
            f"{name}: expected heights <= MAX_HEIGHT = {MAX_HEIGHT} m, got {float(arr[r, c])!r} at row {r}, column {c}"
        )
    return arr


def as_height_rows(a: Any, name: str, *, allow_empty: bool = False) -> tuple[tuple[float, ...], ...]:
    """Nested tuples of float (m) from a nested list / tuple / 2-D array; checks shape and
    values (lists hold real numbers only: no bool, no strings). ValueError naming ``name``."""
    if allow_empty and isinstance(a, (list, tuple)) and len(a) == 0:
        return ()
    if isinstance(a, (list, tuple)):
        if len(a) == 0:
            raise ValueError(f"{name}: expected a non-empty grid, got an empty one")
        for r, row in enumerate(a):
            if not isinstance(row, (list, tuple, np.ndarray)):
                raise ValueError(
                    f"{name}: expected a 2-D grid (rows = y, columns = x), row {r} is {row!r:.60}"
                )
        lengths = {len(row) for row in a}
        if len(lengths) > 1:
            raise ValueError(
                f"{name}: expected rows of equal length (a rectangular grid), got lengths "
                f"{[len(row) for row in a][:20]}"
            )
        if len(a) * len(a[0]) > MAX_BLOCKS:
            raise ValueError(f"{name}: expected at most MAX_BLOCKS = {MAX_BLOCKS} cells, got {len(a)} x {len(a[0])}")
        _check_real_numbers(a, name)
    arr = check_heights_array(a, name)
    return tuple(tuple(float(v) for v in row) for row in arr)


def _check_real_numbers(rows: Sequence, name: str) -> None:
    """Rows of Python / numpy floating numbers (not bool, str, integer arrays' scalars ...)."""
    for r, row in enumerate(rows):
        if isinstance(row, np.ndarray):
            if row.dtype.kind != "f":
                raise ValueError(f"{name}: expected real heights in m, row {r} has dtype {row.dtype}")
            continue
        for c, v in enumerate(row):
            if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.floating)):
                raise ValueError(f"{name}: expected real numbers (m), got {v!r:.40} at row {r}, column {c}")
