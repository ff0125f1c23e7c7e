"""The "Robot Stuck" rule (paper section II-E), written once for numpy and jax.numpy.

The controller remembers the positions it has visited (from the position tracker) and
how often each action was tried at each. At a remembered position the penalty of action
``a`` is ``pf ** n_a`` (``pf`` = 0.8 in the paper), 1 for an action never tried there, and
the action taken is ``argmax_a P(a|s) * Penalty(a)`` (first maximum on ties). So a very
likely action is repeated for several cycles when it does not move the robot (e.g.
P = 0.9 vs 0.1 persists while 0.9 * 0.8^n > 0.1, i.e. 10 cycles), while equally likely
alternatives alternate.

"Same position" (:class:`StuckParams`): a remembered entry matches the current pose
(x, y, yaw) when it is within ``radius`` (default 5 cm) in x, y AND within
``heading_tol_deg`` (default 10 deg) in yaw. The heading test keeps a spin that works
(turns the robot in place) from being counted as "no movement". Defaults: the position
tracker's noise is 5 mm / 0.3 deg (1 sigma) and an atomic action that moves the robot at
all moves it several cm or turns it many degrees, so 5 cm / 10 deg separates "did not
move" from "moved". Of several matching entries the nearest (in x, y) is used.

Memory: a ring buffer of ``capacity`` entries (fixed shapes, so it jits and vmaps); a new
position overwrites the oldest entry once the buffer is full. A non-finite pose matches
nothing (penalty 1) and is not recorded.

Functions are pure; ``xp`` is ``numpy`` or ``jax.numpy``. Imports numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .world_model import wrap_angle

__all__ = ["StuckParams", "StuckState", "stuck_init", "stuck_update", "stuck_penalty", "stuck_choose",
           "stuck_act", "tries_to_switch", "override_settings", "OVERRIDABLE"]

N_ACTIONS = 8


@dataclass(frozen=True)
class StuckParams:
    """Static settings of the rule (hashable).

    capacity: remembered positions (ring buffer). radius: m. heading_tol_deg: deg.
    pf: penalty factor in (0, 1]; 1 disables the rule. n_actions: number of actions.
    """

    capacity: int = 64
    radius: float = 0.05
    heading_tol_deg: float = 10.0
    pf: float = 0.8
    n_actions: int = N_ACTIONS

    def __post_init__(self):
        if int(self.capacity) < 1:
            raise ValueError(f"StuckParams.capacity: expected >= 1, got {self.capacity}")
        if not (0.0 < float(self.pf) <= 1.0):
            raise ValueError(f"StuckParams.pf: expected 0 < pf <= 1, got {self.pf}")
        if not (float(self.radius) > 0 and float(self.heading_tol_deg) > 0):
            raise ValueError(f"StuckParams.radius / heading_tol_deg: expected > 0, got {self.radius}, "
                             f"{self.heading_tol_deg}")

    def to_dict(self) -> dict:
        return {"capacity": int(self.capacity), "radius": float(self.radius),
                "heading_tol_deg": float(self.heading_tol_deg), "pf": float(self.pf),
                "n_actions": int(self.n_actions)}

    @classmethod
    def from_dict(cls, d: dict) -> "StuckParams":
        return cls(**d)


# StuckParams fields an experiment may change in an exported package's rule (`override_settings`)
OVERRIDABLE = ("pf", "radius", "heading_tol_deg")


def override_settings(settings: dict, override=()) -> dict:
    """A package's Robot Stuck settings (its model file's ``stuck``: `StuckParams` fields
    and ``enabled``) with ``override`` ((name, value) pairs, names of `OVERRIDABLE`)
    applied; the result is checked by `StuckParams`. Raises ValueError naming a bad
    field or value."""
    override = dict(override)
    unknown = sorted(set(override) - set(OVERRIDABLE))
    if unknown:
        raise ValueError(f"Robot Stuck override: unknown settings {unknown}; expected some of {list(OVERRIDABLE)}")
    out = {**settings, **{k: float(v) for k, v in override.items()}}
    StuckParams(**{k: v for k, v in out.items() if k != "enabled"})  # refuses a bad value
    return out


class StuckState(NamedTuple):
    """Memory of one robot (pytree; add a leading axis for batches).

    pos: (C, 3) float32 remembered (x m, y m, yaw rad). counts: (C, A) float32 times each
    action was tried there. used: (C,) bool slot holds a position. head: () int32 next
    slot to write.
    """

    pos: object
    counts: object
    used: object
    head: object


def stuck_init(capacity: int = 64, xp=np, n_actions: int = N_ACTIONS) -> StuckState:
    """An empty memory of ``capacity`` positions."""
    return StuckState(
        pos=xp.zeros((capacity, 3), xp.float32),
        counts=xp.zeros((capacity, n_actions), xp.float32),
        used=xp.zeros((capacity,), bool),
        head=xp.zeros((), xp.int32),
    )


def _match(state: StuckState, pose, params: StuckParams, xp):
    """(index of the nearest matching entry, whether any matches) for pose (3,)."""
    pose = xp.asarray(pose, xp.float32)
    d = state.pos[:, :2] - pose[None, :2]
    dxy = xp.sqrt(xp.sum(d * d, axis=1))
    dyaw = xp.abs(wrap_angle(state.pos[:, 2] - pose[2]))
    ok = state.used & (dxy <= params.radius) & (dyaw <= xp.deg2rad(params.heading_tol_deg))
    ok = ok & xp.all(xp.isfinite(pose))
    k = xp.argmin(xp.where(ok, dxy, np.inf))
    return k, xp.any(ok)


def stuck_penalty(state: StuckState, pose, xp=np, params: StuckParams = StuckParams()):
    """Penalty(a) = pf ** n_a at the remembered position matching ``pose`` (3,) = (x, y, yaw);
    ones (A,) where no entry matches. Returns (A,) float32."""
    return _penalty_at(state, _match(state, pose, params, xp), params, xp)


def _penalty_at(state: StuckState, match, params: StuckParams, xp):
    """:func:`stuck_penalty` given ``match`` = :func:`_match` of the pose: (A,) float32."""
    k, found = match
    n = xp.where(found, state.counts[k], 0.0)
    return xp.power(xp.float32(params.pf), n).astype(xp.float32)


def stuck_update(state: StuckState, pose, action, xp=np, params: StuckParams = StuckParams()) -> StuckState:
    """Record that ``action`` (int) was taken at ``pose`` (3,): n_a += 1 at the matching entry,
    or a new entry (overwriting the oldest) when none matches. A non-finite pose leaves the
    state unchanged."""
    pose = xp.asarray(pose, xp.float32)
    return _update_at(state, pose, action, _match(state, pose, params, xp), xp)


def _update_at(state: StuckState, pose, action, match, xp) -> StuckState:
    """:func:`stuck_update` given ``match`` = :func:`_match` of ``pose`` (3,) float32."""
    C, A = state.counts.shape
    k, found = match
    valid = xp.all(xp.isfinite(pose))
    slot = xp.where(found, k, state.head).astype(xp.int32)
    onehot = (xp.arange(A) == action).astype(xp.float32)
    at = (xp.arange(C) == slot) & valid  # (C,) the row written
    fresh = at & ~found  # a new position replaces the row
    counts = xp.where(fresh[:, None], onehot[None, :], state.counts + at[:, None] * onehot[None, :])
    pos = xp.where(fresh[:, None], xp.where(valid, pose, 0.0)[None, :], state.pos)
    used = state.used | fresh
    head = xp.where(valid & ~found, (state.head + 1) % C, state.head).astype(xp.int32)
    return StuckState(pos=pos.astype(xp.float32), counts=counts.astype(xp.float32), used=used, head=head)


def stuck_choose(proba, penalty, xp=np):
    """argmax_a proba[..., a] * penalty[..., a] (first maximum): (...,) int."""
    return xp.argmax(xp.asarray(proba) * xp.asarray(penalty), axis=-1)


def stuck_act(state: StuckState, pose, proba, xp=np, params: StuckParams = StuckParams()):
    """One control cycle: (action () int, penalty (A,), new state). ``proba`` (A,) = P(a|s).

    The same as :func:`stuck_penalty`, :func:`stuck_choose`, :func:`stuck_update` in turn,
    with the pose matched against the memory once."""
    pose = xp.asarray(pose, xp.float32)
    match = _match(state, pose, params, xp)
    pen = _penalty_at(state, match, params, xp)
    a = stuck_choose(proba, pen, xp)
    return a, pen, _update_at(state, pose, a, match, xp)


def tries_to_switch(proba, pf: float, xp=np):
    """Failed tries of the most likely action, at one position, before the rule takes
    another: the smallest t with pf**t * P(a*) < max over the others of P(a).

    proba: (..., A) P(a|s). Returns (...,) float: t >= 1, or inf where every other action
    has P = 0 (the rule can never leave such a leaf) or pf = 1 (the rule is off).
    """
    if not 0.0 < float(pf) <= 1.0:
        raise ValueError(f"pf: expected a penalty factor 0 < pf <= 1, got {pf!r}")
    p = xp.sort(xp.asarray(proba, xp.float64), axis=-1)
    best, second = p[..., -1], p[..., -2]
    ratio = xp.where(second > 0, best / xp.where(second > 0, second, 1.0), xp.inf)
    if float(pf) >= 1.0:
        return xp.full(ratio.shape, xp.inf)
    return xp.where(xp.isfinite(ratio), xp.floor(xp.log(ratio) / -np.log(pf)) + 1.0, xp.inf)

