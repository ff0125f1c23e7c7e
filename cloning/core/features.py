"""Feature extractors: Block Patterns and Planes and Deviations (paper section II-A), the
robot-centred Height-Map Patch, and both paper vectors together.

Written once against an array namespace ``xp`` (numpy or jax.numpy); imports numpy only.
Inputs are a :class:`cloning.core.world_model.RobotGrid` (1 cm robot-relative heights with
coverage) and the frame's measured attitude, pose and corridor goal. Outputs are flat
float32 vectors whose order, names and units are fixed by a versioned :class:`FeatureSpec`
(see docs/features.md). NaN means unknown (< 10 % observed).

Robot frame: x forward, y left, metres; heights relative to the base plane (world_model).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from functools import cached_property, lru_cache
from typing import Callable

import numpy as np

from . import world_model as wm
from .array_api import is_jax, take

BP_VERSION = "bp-1.0"
PD_VERSION = "pd-1.0"
HP_VERSION = "hp-1.0"
BOTH_VERSION = f"{BP_VERSION}+{PD_VERSION}"  # the two vectors' definitions, so either's change changes it
MIN_COVERAGE = 0.10
# m, cell of the Height-Map Patch: the stepfield's block width (10 cm), so a cell holds about
# one block top; 10 x 10 cells of the 1 cm robot grid (docs/decisions.md). A constant of its
# version (hp-1.0), not a FeatureParams field: the settings every model file and dataset
# stores for the paper's extractors stay as they were.
HP_CELL = 0.10


@dataclass(frozen=True)
class Region:
    """An axis-aligned region of interest in the robot frame (metres)."""

    name: str
    x0: float
    x1: float
    y0: float
    y1: float
    set: str  # "A" smaller, "B" larger


# Regions of interest after the paper's Fig. 2 (A: smaller, B: larger; they overlap).
# Chassis 0.44 m long, 0.40 m wide over the wheels; wheels about (+-0.15, +-0.17).
# Bounds lie on the 2 cm Planes-and-Deviations lattice (x = -0.75 + 0.02 k, y = -0.40 + 0.02 k).
REGIONS: tuple[Region, ...] = (
    Region("a_wheel_fl", 0.05, 0.25, 0.10, 0.26, "A"),
    Region("a_wheel_fr", 0.05, 0.25, -0.26, -0.10, "A"),
    Region("a_wheel_rl", -0.25, -0.05, 0.10, 0.26, "A"),
    Region("a_wheel_rr", -0.25, -0.05, -0.26, -0.10, "A"),
    Region("a_under", -0.21, 0.21, -0.12, 0.12, "A"),
    Region("a_ahead", 0.21, 0.45, -0.20, 0.20, "A"),
    Region("a_behind", -0.45, -0.21, -0.20, 0.20, "A"),
    Region("a_left", -0.21, 0.21, 0.20, 0.40, "A"),
    Region("a_right", -0.21, 0.21, -0.40, -0.20, "A"),
    Region("b_ahead", 0.21, 0.75, -0.40, 0.40, "B"),
    Region("b_ahead_left", -0.01, 0.75, 0.00, 0.40, "B"),
    Region("b_ahead_right", -0.01, 0.75, -0.40, 0.00, "B"),
    Region("b_behind", -0.75, -0.21, -0.40, 0.40, "B"),
    Region("b_left", -0.41, 0.41, 0.10, 0.40, "B"),
    Region("b_right", -0.41, 0.41, -0.40, -0.10, "B"),
    Region("b_robot", -0.31, 0.31, -0.30, 0.30, "B"),
)

COMMON = (
    ("pitch", "rad", "measured pitch, positive = nose down"),
    ("roll", "rad", "measured roll, positive = left side up"),
    ("heading_error", "rad", "desired heading minus measured yaw, wrapped to [-pi, pi); positive = turn left"),
    ("corridor_offset", "m", "measured y minus the corridor centre line; positive = left of centre"),
)


@dataclass(frozen=True)
class FeatureParams:
    """Static feature settings (hashable)."""

    world: wm.WorldModelParams = field(default_factory=wm.WorldModelParams)
    bp_cell: float = 0.05  # m
    pd_cell: float = 0.02  # m, lattice on which planes are fitted
    min_coverage: float = MIN_COVERAGE
    dev_quantum: float = 0.001  # m; residuals compared in 1 mm steps (deterministic ties)
    regions: tuple[Region, ...] = REGIONS

    def factor(self, cell: float) -> int:
        f = cell / self.world.grid_cell
        if abs(f - round(f)) > 1e-6 or self.world.nx % round(f) or self.world.ny % round(f):
            raise ValueError(f"cell {cell} m must tile the {self.world.nx}x{self.world.ny} grid of {self.world.grid_cell} m")
        return int(round(f))

    @cached_property
    def pd_layout(self):
        """:func:`_pd_layout` of these params, computed once per params object (kept in its
        ``__dict__``: not a field, so neither compared nor hashed; an ``lru_cache`` would
        hash the whole frozen dataclass, regions included, on every call)."""
        return _pd_layout(self)


@dataclass(frozen=True)
class FeatureSpec:
    """Names, units and meaning of every entry of a feature vector, plus a version."""

    extractor: str
    version: str
    names: tuple[str, ...]
    units: tuple[str, ...]
    descriptions: tuple[str, ...]
    settings: dict

    def __len__(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def to_dict(self) -> dict:
        return {
            "extractor": self.extractor,
            "version": self.version,
            "features": [
                {"name": n, "unit": u, "description": d} for n, u, d in zip(self.names, self.units, self.descriptions)
            ],
            "settings": self.settings,
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1, sort_keys=True)


def _settings(params: FeatureParams) -> dict:
    d = asdict(params)
    d["regions"] = [asdict(r) for r in params.regions]
    return d


@lru_cache(maxsize=8)
def block_patterns_spec(params: FeatureParams = FeatureParams()) -> FeatureSpec:
    """Spec of :func:`block_patterns`: ``bp_x{i:02d}_y{j:02d}`` then the common features.

    Cell (i, j) centre: x = grid_x0 + (i + .5) * bp_cell (i = 0 rearmost), y = grid_y0 +
    (j + .5) * bp_cell (j = 0 rightmost)."""
    f = params.factor(params.bp_cell)
    nx, ny = params.world.nx // f, params.world.ny // f
    names, units, desc = [], [], []
    for i in range(nx):
        for j in range(ny):
            cx = params.world.grid_x[0] + (i + 0.5) * params.bp_cell
            cy = params.world.grid_y[0] + (j + 0.5) * params.bp_cell
            names.append(f"bp_x{i:02d}_y{j:02d}")
            units.append("m")
            desc.append(f"mean robot-relative height of the {params.bp_cell} m cell centred at x={cx:+.3f}, y={cy:+.3f} m")
    for n, u, d in COMMON:
        names.append(n), units.append(u), desc.append(d)
    return FeatureSpec("block_patterns", BP_VERSION, tuple(names), tuple(units), tuple(desc), _settings(params))


PD_PER_REGION = (
    ("height", "m", "mean robot-relative height (the plane of best fit at the centroid of observed cells)"),
    ("slope", "rad", "steepness of the plane of best fit (angle from horizontal)"),
    ("slope_dir", "rad", "uphill direction of the plane, robot frame: 0 = forward, +pi/2 = left"),
    ("dev_x", "m", "x (forward) of the cell deviating most from the plane"),
    ("dev_y", "m", "y (left) of the cell deviating most from the plane"),
    ("dev_z", "m", "signed size of that deviation (+ protrusion, - hole); 0 at the region centre if < 1 mm"),
)


@lru_cache(maxsize=8)
def planes_deviations_spec(params: FeatureParams = FeatureParams()) -> FeatureSpec:
    """Spec of :func:`planes_deviations`: ``{region}_{feature}`` then the common features."""
    names, units, desc = [], [], []
    for r in params.regions:
        for n, u, d in PD_PER_REGION:
            names.append(f"{r.name}_{n}")
            units.append(u)
            desc.append(f"{d}; region {r.set} x [{r.x0:+.2f}, {r.x1:+.2f}] y [{r.y0:+.2f}, {r.y1:+.2f}] m")
    for n, u, d in COMMON:
        names.append(n), units.append(u), desc.append(d)
    return FeatureSpec("planes_deviations", PD_VERSION, tuple(names), tuple(units), tuple(desc), _settings(params))


# --------------------------------------------------------------------------------------


def common_features(frame, xp=np):
    """(4,) float32: pitch, roll, heading_error, corridor_offset (see COMMON)."""
    att = xp.asarray(frame.attitude, xp.float32)
    pose = xp.asarray(frame.pose, xp.float32)
    goal = xp.asarray(frame.goal, xp.float32)
    head = wm.wrap_angle(goal[2] - pose[2])
    off = pose[1] - 0.5 * (goal[0] + goal[1])
    return xp.stack([att[1], att[0], head, off]).astype(xp.float32)


def block_sums(a, f: int):
    """(nx // f, ny // f) sums of the f x f blocks of ``a`` (nx, ny).

    Strided slices added one phase at a time along each axis: the additions, in order, of
    numpy's ``a.reshape(nx // f, f, ny).sum(axis=1).reshape(nx // f, ny // f, f)
    .sum(axis=2)`` (which starts each sum from +0, hence the final ``+ 0.0``: an all -0
    block sums to +0), so the result is bit-identical to it (tests/cloning/core/test_features.py);
    several times faster, as numpy's sum over a short last axis pays a loop per output.
    From f = 8 numpy sums the last axis pairwise, so there the reshape-and-sum is used.
    """
    nx, ny = a.shape
    if f >= 8:
        return a.reshape(nx // f, f, ny).sum(axis=1).reshape(nx // f, ny // f, f).sum(axis=2)
    rows = a[0::f]
    for k in range(1, f):
        rows = rows + a[k::f]
    out = rows[:, 0::f]
    for k in range(1, f):
        out = out + rows[:, k::f]
    return out + 0.0


def _pool(grid: wm.RobotGrid, f: int, xp):
    """Pool the fine grid by f x f: (mean height of observed cells, observed fraction),
    each (nx // f, ny // f)."""
    obs = grid.observed
    hz = xp.where(obs > 0, grid.height, 0.0) * obs
    s = block_sums(hz, f)
    c = block_sums(obs, f)
    return s / xp.maximum(c, 1e-12), c / (f * f)


def block_patterns(grid: wm.RobotGrid, frame, params: FeatureParams = FeatureParams(), xp=np):
    """Block Patterns vector (484,) float32: 30 x 16 cells of 5 cm (along x, across y) in
    row-major order (i along, j across), NaN where < 10 % observed, then the 4 common."""
    h, frac = _pool(grid, params.factor(params.bp_cell), xp)
    bp = xp.where(frac >= params.min_coverage, h, np.nan).reshape(-1)
    return xp.concatenate([bp.astype(xp.float32), common_features(frame, xp)])


def _pd_layout(params: FeatureParams):
    """Static gather layout of the regions on the pd_cell lattice (numpy): idx (R, K) int32
    flat lattice index (padded to the largest region), pad (R, K) 1 for real cells, X, Y
    (R, K) m relative to the region centre, centre (R, 2) m, ncell (R,)."""
    f = params.factor(params.pd_cell)
    w = params.world
    nx, ny = w.nx // f, w.ny // f
    cx = w.grid_x[0] + (np.arange(nx) + 0.5) * params.pd_cell
    cy = w.grid_y[0] + (np.arange(ny) + 0.5) * params.pd_cell
    spans = []
    for r in params.regions:
        i0, i1 = [int(round((v - w.grid_x[0]) / params.pd_cell)) for v in (r.x0, r.x1)]
        j0, j1 = [int(round((v - w.grid_y[0]) / params.pd_cell)) for v in (r.y0, r.y1)]
        if not (0 <= i0 < i1 <= nx and 0 <= j0 < j1 <= ny):
            raise ValueError(f"region {r.name} lies outside the robot grid")
        ii, jj = np.meshgrid(np.arange(i0, i1), np.arange(j0, j1), indexing="ij")
        spans.append((ii.reshape(-1), jj.reshape(-1), 0.5 * (r.x0 + r.x1), 0.5 * (r.y0 + r.y1)))
    K = max(len(s[0]) for s in spans)
    R = len(spans)
    idx = np.zeros((R, K), np.int32)
    pad = np.zeros((R, K), np.float32)
    X = np.zeros((R, K), np.float32)
    Y = np.zeros((R, K), np.float32)
    centre = np.zeros((R, 2), np.float32)
    ncell = np.zeros((R,), np.float32)
    for k, (ii, jj, mx, my) in enumerate(spans):
        m = len(ii)
        idx[k, :m] = ii * ny + jj
        pad[k, :m] = 1.0
        X[k, :m] = cx[ii] - mx
        Y[k, :m] = cy[jj] - my
        centre[k] = (mx, my)
        ncell[k] = m
    out = idx, pad, X, Y, centre, ncell
    for a in out:
        a.setflags(write=False)
    return out


def _regions_stack(a, params: FeatureParams, K: int, xp):
    """(R, K): each region's cells of the pd lattice ``a`` (row-major), zero-padded to K."""
    w = params.world
    rows = []
    for r in params.regions:
        i0, i1 = [int(round((v - w.grid_x[0]) / params.pd_cell)) for v in (r.x0, r.x1)]
        j0, j1 = [int(round((v - w.grid_y[0]) / params.pd_cell)) for v in (r.y0, r.y1)]
        v = a[i0:i1, j0:j1].reshape(-1)
        m = (i1 - i0) * (j1 - j0)
        rows.append(v if m == K else xp.concatenate([v, xp.zeros((K - m,), a.dtype)]))
    return xp.stack(rows)


def planes_deviations(grid: wm.RobotGrid, frame, params: FeatureParams = FeatureParams(), xp=np):
    """Planes and Deviations vector (R*6 + 4,) float32, order of :func:`planes_deviations_spec`.

    Per region: weighted least-squares plane z = mz + b (x - mx) + c (y - my) over the 2 cm
    lattice cells (weight = observed fraction of the cell); height = mz (the plane at the
    centroid of the observed cells = their weighted mean height), slope = atan(|(b, c)|),
    slope_dir = atan2(c, b); the greatest deviation is the cell with the largest |residual|
    (compared in 1 mm steps; the first cell in row-major order wins ties). NaN where < 10 %
    of the region is observed, and (slope and deviation) where the observed cells are
    (nearly) collinear so that no plane can be fitted.
    """
    idx, pad, X, Y, centre, ncell = params.pd_layout
    h, frac = _pool(grid, params.factor(params.pd_cell), xp)
    R, K = idx.shape
    if is_jax(xp):  # static slices: XLA's batched gathers are slow under vmap
        hf = _regions_stack(h, params, K, xp)
        w = _regions_stack(frac, params, K, xp)  # padding cells carry weight 0
    else:  # one fancy-index gather: fewer numpy calls (same values)
        hf = take(xp, h.reshape(-1), idx)
        w = take(xp, frac.reshape(-1), idx) * pad
    X = xp.asarray(X)
    Y = xp.asarray(Y)
    S = xp.sum(w, axis=1)
    cover = S / xp.asarray(ncell)
    Si = 1.0 / xp.maximum(S, 1e-12)
    mx = xp.sum(w * X, axis=1) * Si
    my = xp.sum(w * Y, axis=1) * Si
    mz = xp.sum(w * hf, axis=1) * Si
    dx = X - mx[:, None]
    dy = Y - my[:, None]
    dz = hf - mz[:, None]
    wdx = w * dx
    wdy = w * dy
    cxx = xp.sum(wdx * dx, axis=1) * Si
    cyy = xp.sum(wdy * dy, axis=1) * Si
    cxy = xp.sum(wdx * dy, axis=1) * Si
    cxz = xp.sum(wdx * dz, axis=1) * Si
    cyz = xp.sum(wdy * dz, axis=1) * Si
    det = cxx * cyy - cxy * cxy
    fit = det > 1e-3 * (cxx + cyy) ** 2 + 1e-12
    deti = 1.0 / xp.where(fit, det, 1.0)
    b = (cxz * cyy - cyz * cxy) * deti
    c = (cyz * cxx - cxz * cxy) * deti
    slope = xp.arctan(xp.sqrt(b * b + c * c))
    sdir = xp.arctan2(c, b)
    res = dz - b[:, None] * dx - c[:, None] * dy
    score = xp.where(w > 0, xp.floor(xp.abs(res) * (1.0 / params.dev_quantum)), -1.0)
    k = xp.argmax(score, axis=1) + xp.arange(R) * K  # flat index of each region's pick
    big = score.reshape(-1)[k] > 0
    cen = xp.asarray(centre)
    dev_x = xp.where(big, X.reshape(-1)[k], 0.0) + cen[:, 0]
    dev_y = xp.where(big, Y.reshape(-1)[k], 0.0) + cen[:, 1]
    dev_z = xp.where(big, res.reshape(-1)[k], 0.0)
    known = cover >= params.min_coverage
    ok = known & fit
    nan = np.float32(np.nan)
    out = xp.stack(
        [
            xp.where(known, mz, nan),
            xp.where(ok, slope, nan),
            xp.where(ok, sdir, nan),
            xp.where(ok, dev_x, nan),
            xp.where(ok, dev_y, nan),
            xp.where(ok, dev_z, nan),
        ],
        axis=1,
    ).reshape(-1)
    return xp.concatenate([out.astype(xp.float32), common_features(frame, xp)])


@lru_cache(maxsize=8)
def height_patch_spec(params: FeatureParams = FeatureParams()) -> FeatureSpec:
    """Spec of :func:`height_patch`: ``hp_x{i:02d}_y{j:02d}_height`` of every cell, then
    ``hp_x{i:02d}_y{j:02d}_unknown`` of every cell, then the common features.

    Cell (i, j) of `HP_CELL` m centre: x = grid_x0 + (i + .5) * HP_CELL (i = 0 rearmost),
    y = grid_y0 + (j + .5) * HP_CELL (j = 0 rightmost); the cells tile the robot grid."""
    f = params.factor(HP_CELL)
    nx, ny = params.world.nx // f, params.world.ny // f
    cells = [(i, j, params.world.grid_x[0] + (i + 0.5) * HP_CELL, params.world.grid_y[0] + (j + 0.5) * HP_CELL)
             for i in range(nx) for j in range(ny)]
    names = [f"hp_x{i:02d}_y{j:02d}_height" for i, j, _, _ in cells]
    units = ["m"] * len(cells)
    desc = [f"mean known height above the base plane of the {HP_CELL} m cell centred at x={cx:+.2f}, y={cy:+.2f} m "
            f"(NaN where < {params.min_coverage:g} of it is observed)" for _, _, cx, cy in cells]
    names += [f"hp_x{i:02d}_y{j:02d}_unknown" for i, j, _, _ in cells]
    units += [""] * len(cells)
    desc += [f"unknown (never observed) fraction, 0..1, of the {HP_CELL} m cell centred at x={cx:+.2f}, y={cy:+.2f} m"
             for _, _, cx, cy in cells]
    for n, u, d in COMMON:
        names.append(n), units.append(u), desc.append(d)
    return FeatureSpec("height_patch", HP_VERSION, tuple(names), tuple(units), tuple(desc), _settings(params))


def height_patch(grid: wm.RobotGrid, frame, params: FeatureParams = FeatureParams(), xp=np):
    """Height-Map Patch vector (2 * 15 * 8 + 4 = 244,) float32 at the defaults: the robot
    grid pooled into `HP_CELL` cells (15 along x, 8 across y, row-major: i along, j
    across); per cell the mean height of its observed 1 cm cells above the base plane (m;
    NaN where < ``min_coverage`` of the cell is observed), then per cell its unknown
    fraction (1 - observed fraction), then the 4 common features."""
    h, frac = _pool(grid, params.factor(HP_CELL), xp)
    height = xp.where(frac >= params.min_coverage, h, np.nan).reshape(-1)
    unknown = (1.0 - frac).reshape(-1)
    return xp.concatenate([height.astype(xp.float32), unknown.astype(xp.float32), common_features(frame, xp)])


@lru_cache(maxsize=8)
def paper_both_spec(params: FeatureParams = FeatureParams()) -> FeatureSpec:
    """Spec of :func:`paper_both`: the Block Patterns names, then the Planes and Deviations
    names but its (shared) common features: the dataset's paper columns, in their order."""
    bp, pd = block_patterns_spec(params), planes_deviations_spec(params)
    n = len(pd) - len(COMMON)
    return FeatureSpec("paper_both", BOTH_VERSION, bp.names + pd.names[:n], bp.units + pd.units[:n],
                       bp.descriptions + pd.descriptions[:n], _settings(params))


def paper_both(grid: wm.RobotGrid, frame, params: FeatureParams = FeatureParams(), xp=np):
    """Both paper vectors together (484 + 96 = 580,) float32: :func:`block_patterns` (its
    common features included), then :func:`planes_deviations` without its common features."""
    pd = planes_deviations(grid, frame, params, xp)
    return xp.concatenate([block_patterns(grid, frame, params, xp), pd[: pd.shape[0] - len(COMMON)]])


@dataclass(frozen=True)
class Extractor:
    """One feature extractor of the registry :data:`EXTRACTORS`.

    name: its key (the dataset's, the model file's and the command line's name for it).
    label: its name in reports (the paper's). version: of its feature definition, written
    into its :class:`FeatureSpec`, every dataset and every model file; a change of what it
    computes must change it (the runtime refuses a model file of another version).
    spec: ``spec(params) -> FeatureSpec`` (names, units, meaning), cached. extract:
    ``extract(grid, frame, params, xp) -> (len(spec(params)),) float32`` (NaN = unknown),
    written once against ``xp`` (numpy or jax.numpy) as the functions above: the runtime
    calls it with numpy, the JAX replay and episodes under ``jit``/``vmap``.
    """

    name: str
    label: str
    version: str
    spec: Callable[[FeatureParams], FeatureSpec]
    extract: Callable

    def size(self, params: FeatureParams = FeatureParams()) -> int:
        """The length of its vector: ``len(spec(params))``."""
        return len(self.spec(params))


# name -> Extractor: the one table of extractors and their versions, for the dataset, the
# runtime (this module is shipped in the package), the pipeline and the command line
EXTRACTORS: dict[str, Extractor] = {}


def register_extractor(ext: Extractor, replace: bool = False) -> Extractor:
    """Add ``ext`` to :data:`EXTRACTORS` under ``ext.name`` (ValueError if the name is taken,
    unless ``replace``, or if a name, label or version is empty); returns it."""
    if not isinstance(ext, Extractor):
        raise ValueError(f"register_extractor: expected an Extractor, got {type(ext).__name__}")
    for f in ("name", "label", "version"):
        if not isinstance(getattr(ext, f), str) or not getattr(ext, f):
            raise ValueError(f"register_extractor: Extractor.{f} must be a non-empty string, got {getattr(ext, f)!r}")
    if not (callable(ext.spec) and callable(ext.extract)):
        raise ValueError(f"register_extractor: {ext.name}: spec and extract must be functions")
    if ext.name in EXTRACTORS and not replace:
        raise ValueError(f"register_extractor: an extractor {ext.name!r} is registered already (replace=True to replace it)")
    EXTRACTORS[ext.name] = ext
    return ext


def unregister_extractor(name: str) -> Extractor:
    """Remove the extractor ``name`` from :data:`EXTRACTORS` and return it."""
    extractor(name)
    return EXTRACTORS.pop(name)


def extractor(name: str) -> Extractor:
    """The registered extractor called ``name`` (a key of `EXTRACTORS`); ValueError otherwise."""
    if name not in EXTRACTORS:
        raise ValueError(f"extractor: expected one of {tuple(EXTRACTORS)}, got {name!r}")
    return EXTRACTORS[name]


register_extractor(Extractor("block_patterns", "Block Patterns", BP_VERSION, block_patterns_spec, block_patterns))
register_extractor(Extractor("planes_deviations", "Planes and Deviations", PD_VERSION, planes_deviations_spec,
                             planes_deviations))
register_extractor(Extractor("height_patch", "Height-Map Patch", HP_VERSION, height_patch_spec, height_patch))
register_extractor(Extractor("paper_both", "Block Patterns + Planes and Deviations", BOTH_VERSION, paper_both_spec,
                             paper_both))
# the extractors `step` computes, in the order it returns their vectors: the dataset's
# columns always (another extractor's are added where a run asks for it: `step_vectors`)
STEP_EXTRACTORS = ("block_patterns", "planes_deviations")


# --------------------------------------------------------------------------------------
# The whole chain: frame -> world model -> both feature vectors
# --------------------------------------------------------------------------------------


def step(state: wm.WorldState, frame, cam: wm.Camera, params: FeatureParams = FeatureParams(), xp=np):
    """Fuse ``frame`` and extract both vectors: returns (state, grid, bp (484,), pd (100,)).

    A dropped frame (``FLAG_BAD_RANGE`` / ``FLAG_BAD_POSE``) gives all-NaN feature vectors
    (masked, never stale data); the store is unchanged. Use :func:`step_checked` on the
    robot to get a ValueError instead.
    """
    state = wm.update(state, frame, cam, params.world, xp)
    grid = wm.robot_grid(state, params.world, xp)
    bp = block_patterns(grid, frame, params, xp)
    pd = planes_deviations(grid, frame, params, xp)
    dropped = (state.flags & (wm.FLAG_BAD_RANGE | wm.FLAG_BAD_POSE)) > 0
    bp = xp.where(dropped, np.float32(np.nan), bp)
    pd = xp.where(dropped, np.float32(np.nan), pd)
    return state, grid, bp, pd


def step_checked(state: wm.WorldState, frame, cam: wm.Camera, params: FeatureParams = FeatureParams()):
    """numpy path for the robot: :func:`step` after :func:`world_model.check_frame`
    (ValueError on a bad frame or a pose jump)."""
    wm.check_frame(frame, cam, state, params.world)
    return step(state, frame, cam, params, np)


def step_extractor(state: wm.WorldState, frame, cam: wm.Camera, name: str, params: FeatureParams = FeatureParams(),
                   xp=np):
    """Fuse ``frame`` and compute one registered extractor's vector: returns (state, grid,
    x (``EXTRACTORS[name].size(params)``,) float32). The same world model update, the same
    function and the same dropped-frame rule (all NaN) as :func:`step`, so for the
    extractors of `STEP_EXTRACTORS` x is the vector :func:`step` returns for it."""
    ext = extractor(name)
    state = wm.update(state, frame, cam, params.world, xp)
    grid = wm.robot_grid(state, params.world, xp)
    x = ext.extract(grid, frame, params, xp)
    dropped = (state.flags & (wm.FLAG_BAD_RANGE | wm.FLAG_BAD_POSE)) > 0
    return state, grid, xp.where(dropped, np.float32(np.nan), x)


def step_vectors(state: wm.WorldState, frame, cam: wm.Camera, names, params: FeatureParams = FeatureParams(), xp=np):
    """Fuse ``frame`` and compute the vectors of the registered extractors ``names`` (a
    tuple, in order): returns (state, grid, tuple of (``EXTRACTORS[n].size(params)``,)
    float32), each all NaN on a dropped frame. For ``names == STEP_EXTRACTORS`` this is
    :func:`step` itself (the same program), else the same world model update and rule."""
    names = tuple(names)
    if names == STEP_EXTRACTORS:
        state, grid, bp, pd = step(state, frame, cam, params, xp)
        return state, grid, (bp, pd)
    exts = [extractor(n) for n in names]
    state = wm.update(state, frame, cam, params.world, xp)
    grid = wm.robot_grid(state, params.world, xp)
    dropped = (state.flags & (wm.FLAG_BAD_RANGE | wm.FLAG_BAD_POSE)) > 0
    return state, grid, tuple(xp.where(dropped, np.float32(np.nan), e.extract(grid, frame, params, xp)) for e in exts)


def jax_step_fn(cam: wm.Camera, params: FeatureParams = FeatureParams(), batched: bool = True):
    """Jitted ``step`` for JAX; ``batched`` vmaps over a leading robot axis of state and
    frame. Returns f(state, frame) -> (state, grid, bp, pd)."""
    import jax
    import jax.numpy as jnp

    f = lambda s, fr: step(s, fr, cam, params, jnp)  # noqa: E731
    return jax.jit(jax.vmap(f) if batched else f)


def jax_scan_fn(cam: wm.Camera, params: FeatureParams = FeatureParams()):
    """Jitted drive over time for a batch: f(state (B, ...), frames (T, B, ...)) ->
    (final state, bp (T, B, 484), pd (T, B, 100)); ``lax.scan`` over T, ``vmap`` over B."""
    import jax
    import jax.numpy as jnp

    one = jax.vmap(lambda s, fr: step(s, fr, cam, params, jnp))

    def body(s, fr):
        s, _, bp, pd = one(s, fr)
        return s, (bp, pd)

    def run(state, frames):
        s, (bp, pd) = jax.lax.scan(body, state, frames)
        return s, bp, pd

    return jax.jit(run)


def batch_state(params: FeatureParams, batch: int):
    """An empty JAX world state with a leading batch axis."""
    import jax.numpy as jnp

    s = wm.init_state(params.world, jnp)
    return wm.WorldState(*[jnp.broadcast_to(a, (batch,) + a.shape) for a in s])
