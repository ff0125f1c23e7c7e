"""The instructor as a labeller: its action from any rest state (DAgger, Ross et al. 2011).

A *label* of a visited state is what the autonomous instructor would do there: one 1 m
search (`search.astar.astar`, the demonstrations' settings: weighted A*, node budget,
K) from that exact rest state to the goal line 1 m ahead of it (capped at the corridor's
far end), with frozen stochasticity inside the search; the label is the first action of
the path found. A search that finds no path within its budget (status "budget" or
"exhausted") gives no label: ``Labels.action`` is -1 there and ``Labels.status`` says why,
never a made-up action.

Many labels are many independent searches: `label_states` runs them through one
`search.multiplexer.Multiplexer`, at most ``pool`` at once (a finished search's place is taken
by the next), so each backend call holds every active search's K nodes x 8 actions on
either backend.

Keys: the search of state ``j`` uses ``keys[j]``; `label_keys` derives them from a seed,
the terrain ids and the control cycles, ``fold_in(fold_in(PRNGKey(seed), terrain_id),
cycle)``, so a state's label does not depend on which other states are labelled with it,
in which order, or in how large a pool.

The choice's weight (VIPER, Bastani et al. 2018): how much it matters which action is
taken from the state, estimated from the search already made. Q(a) is the cost (actions)
to the goal line after taking a first: for the label, the path's cost; for an action
whose result was pruned as fatal (flipped, left the corridor, off the terrain)
`FATAL_COST`; for one that did not move, 1 + the path's cost (a wasted cycle); for any
other, 1 + its result's distance to the goal line over the flat-ground forward progress
(`search.astar.FLAT_FORWARD_PROGRESS`, 0.225 m per action: a typical, not an admissible,
estimate; the admissible heuristic's 0.30 m would make every gap nearly 0). The weight is
max_a Q(a) - Q(label), clipped to [0, FATAL_COST] cycles.

Denoised labels (issue 38): `majority_labels` labels each state with R searches under
independent keys (`repeat_keys`: repeat 0 is the state's own key, so R = 1 is the single
search above) in one `label_states` batch, and keeps the strict majority of their R
outcomes (a first action, or "no path"). A state without a strict majority (more than R/2
of the searches) is a *tie*: no label (action -1, status "tie"), never the first search's
action. ``Labels.agreement`` is the share of the R searches whose outcome is the majority's
(the largest share for a tie; 1 for a single search).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from emu_mjx.sim import Outcome, RestState
from search.astar import FLAT_FORWARD_PROGRESS, SearchConfig, astar
from search.keys import N_ACTIONS, fold_in
from search.multiplexer import Multiplexer

__all__ = ["Labels", "agreement_counts", "choice_weight", "label_keys", "label_states", "label_states_sharded",
           "majority_labels", "majority_of", "repeat_keys", "repeat_searches", "FATAL_COST", "REPEAT_SALT"]

FATAL_COST = 10.0  # cycles charged for an action that ends the run (flip, corridor exit): the weights' cap
REPEAT_SALT = 0x5EA2C4  # repeat r >= 1 of a state's search: fold_in(fold_in(key, REPEAT_SALT), r) (`repeat_keys`)


@dataclasses.dataclass(frozen=True)
class Labels:
    """The instructor's labels of N states.

    Attributes:
      action: (N,) int32 the instructor's action (0..7), -1 where its search found no path
        (or, for majority labels, where the searches tie).
      status: (N,) str "found", "budget" (node budget spent), "exhausted" (frontier empty), or
        "tie" (majority labels without a strict majority, `majority_of`).
      footprint: (N,) m the search's sensing footprint from the state (NaN without a path).
      cost: (N,) int32 actions of the path found (-1 without one).
      goal_x: (N,) m the goal line of each search.
      expansions: (N,) int64 node expansions of each search.
      weight: (N,) float64 the choice's weight (module docstring); 0 without a path.
      agreement: (N,) float64 share of the state's R searches whose outcome is the majority's
        (`majority_of`; None given: 1, a single search's).
    """

    action: np.ndarray
    status: np.ndarray
    footprint: np.ndarray
    cost: np.ndarray
    goal_x: np.ndarray
    expansions: np.ndarray
    weight: np.ndarray
    agreement: np.ndarray | None = None

    def __post_init__(self):
        if self.agreement is None:
            object.__setattr__(self, "agreement", np.ones(len(self.action)))

    def __len__(self) -> int:
        return int(len(self.action))

    @property
    def labelled(self) -> np.ndarray:
        """(N,) bool: states the instructor labelled (its search found a path)."""
        return self.action >= 0

    def counts(self) -> dict:
        """{"states", "labelled", "budget", "exhausted", "expansions"} for reports."""
        return {"states": len(self), "labelled": int(self.labelled.sum()),
                "budget": int(np.sum(self.status == "budget")), "exhausted": int(np.sum(self.status == "exhausted")),
                "expansions": int(self.expansions.sum())}

    @staticmethod
    def concatenate(parts) -> "Labels":
        parts = list(parts)
        if not parts:
            return Labels(np.zeros(0, np.int32), np.zeros(0, "<U9"), np.zeros(0), np.zeros(0, np.int32), np.zeros(0),
                          np.zeros(0, np.int64), np.zeros(0))
        return Labels(*(np.concatenate([getattr(p, f.name) for p in parts]) for f in dataclasses.fields(Labels)))

    def take(self, idx) -> "Labels":
        return Labels(*(getattr(self, f.name)[idx] for f in dataclasses.fields(Labels)))

    @staticmethod
    def array_names(prefix: str = "") -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(names every stored `Labels` holds, names it may lack): the fields with `prefix`;
        ``agreement`` is optional (files written before it read as single-search labels)."""
        names = [prefix + f.name for f in dataclasses.fields(Labels)]
        return tuple(n for n in names if n != prefix + "agreement"), (prefix + "agreement",)

    @staticmethod
    def from_arrays(arrays: dict, prefix: str = "") -> "Labels":
        """`Labels` from {prefix + field: array} (`array_names`; a missing agreement: 1)."""
        return Labels(**{f.name: arrays.get(prefix + f.name) for f in dataclasses.fields(Labels)})


def label_keys(seed: int, terrain_id, cycle) -> np.ndarray:
    """(N, 2) uint32 search keys ``fold_in(fold_in(PRNGKey(seed), terrain_id[j]), cycle[j])``."""
    import jax

    t = np.asarray(terrain_id, np.int64)
    c = np.asarray(cycle, np.int64)
    if t.shape != c.shape or t.ndim != 1:
        raise ValueError(f"terrain_id, cycle: expected two (N,) arrays, got shapes {t.shape} and {c.shape}")
    if len(t) == 0:
        return np.zeros((0, 2), np.uint32)
    base = jax.random.PRNGKey(int(seed))
    fold = jax.vmap(lambda a, b: jax.random.fold_in(jax.random.fold_in(base, a), b))
    return np.asarray(fold(np.asarray(t & 0xFFFFFFFF, np.uint32), np.asarray(c & 0xFFFFFFFF, np.uint32)),
                      np.uint32).reshape(len(t), 2)


def choice_weight(res) -> float:
    """The choice's weight (cycles, in [0, `FATAL_COST`]) from one found search (`search.astar.
    SearchResult`; module docstring)."""
    cost = float(len(res.actions))
    q = np.full(8, np.nan)  # NaN: never simulated (a start already past the goal line)
    for a in range(8):
        out, x = int(res.root_outcome[a]), float(res.root_child_x[a])
        if out < 0:
            continue
        if out == Outcome.STUCK:
            q[a] = 1.0 + cost
        elif math.isnan(x):  # pruned as fatal: flipped, left the corridor, off the terrain
            q[a] = FATAL_COST
        else:
            q[a] = 1.0 + max(0.0, res.goal_x - x) / FLAT_FORWARD_PROGRESS
    q[int(res.actions[0])] = cost
    return float(np.clip(np.nanmax(q) - cost, 0.0, FATAL_COST))


def _one(terrain_index: int, start: RestState, goal_x: float, key, cfg: SearchConfig, x_limits):
    res = yield from astar(terrain_index, start, goal_x, key, cfg, x_limits)
    return res


def label_states(backend, terrain_index, states: RestState, poses, keys, config: SearchConfig = SearchConfig(),
                 pool: int = 64, progress: bool = False) -> Labels:
    """The instructor's label of every state (see the module docstring).

    Args:
      backend: an `emu_mjx.sim.Backend` whose terrains the states are on.
      terrain_index: (N,) int the terrain of each state (indices into ``backend.terrains``).
      states: `RestState` of the N states (qpos (N, 11), qvel (N, 10)).
      poses: (N, 3) x, y (m), yaw (rad) of the states (the goal line is 1 m ahead in x).
      keys: (N, 2) uint32 one search key per state (`label_keys`).
      config: the search's settings (goal_distance: how far ahead the goal line lies).
      pool: searches in flight at once.
      progress: a tqdm bar over the states.
    Returns `Labels` of the N states, in order.
    """
    k = np.asarray(terrain_index, np.int64)
    poses = np.asarray(poses, np.float64)
    keys = np.asarray(keys, np.uint32)
    N = len(k)
    if len(states) != N or poses.shape != (N, 3) or keys.shape != (N, 2):
        raise ValueError(f"label_states: expected {N} states, (N, 3) poses and (N, 2) keys; got {len(states)}, "
                         f"{poses.shape} and {keys.shape}")
    if not (isinstance(pool, int) and pool >= 1):
        raise ValueError(f"pool: expected an integer >= 1, got {pool!r}")
    tb = backend.terrains
    goal_x = np.minimum(poses[:, 0] + config.goal_distance, tb.x_end[k]) if N else np.zeros(0)
    mux = Multiplexer(backend)
    bar = None
    if progress and N:
        from tqdm import tqdm

        bar = tqdm(total=N, desc="labels", unit="state")
    nxt, done = 0, 0
    while nxt < N or len(mux):
        while nxt < N and len(mux) < pool:
            x0, x1, _, _ = tb.extent(int(k[nxt]))
            mux.add(nxt, _one(int(k[nxt]), states[[nxt]], float(goal_x[nxt]), keys[nxt], config, (x0, x1)))
            nxt += 1
        if len(mux):
            mux.step()
        if bar is not None:
            bar.update(len(mux.finished) - done)
            done = len(mux.finished)
    if bar is not None:
        bar.close()
    results = [mux.finished[j] for j in range(N)]
    found = np.array([r.found and len(r.actions) > 0 for r in results], bool)
    return Labels(
        action=np.array([int(r.actions[0]) if f else -1 for r, f in zip(results, found)], np.int32),
        status=np.array([r.status if (f or r.status != "found") else "exhausted" for r, f in zip(results, found)]),
        footprint=np.array([float(r.footprint[0]) if f else math.nan for r, f in zip(results, found)]),
        cost=np.array([r.cost if f else -1 for r, f in zip(results, found)], np.int32),
        goal_x=goal_x.astype(np.float64),
        expansions=np.array([r.stats.expansions for r in results], np.int64),
        weight=np.array([choice_weight(r) if f else 0.0 for r, f in zip(results, found)]))


class _LabelTask:
    """The worker side of `label_states_sharded` (`search.distributed` builds it in each
    worker): the terrains' backend built once from their specs, then each part's states
    labelled with `label_states`. ranges: part -> (a, b) of the N states; the other
    arguments as `label_states_sharded` takes them (arrays)."""

    def __init__(self, specs, backend: str, backend_kw: dict, terrain_index, qpos, qvel, poses, keys,
                 config: SearchConfig, pool: int, ranges: list):
        from emu_mjx import build_terrain, make_backend

        self.backend = make_backend(backend, [build_terrain(s) for s in specs], **backend_kw)
        self.k, self.qpos, self.qvel, self.poses, self.keys = terrain_index, qpos, qvel, poses, keys
        self.config, self.pool, self.ranges = config, pool, ranges

    def run(self, parts):
        """Yields ("part", p, Labels of part p, counters) per part, then ("end", {})."""
        import time

        for p in parts:
            a, b = self.ranges[p]
            t0 = time.perf_counter()
            lab = label_states(self.backend, self.k[a:b], RestState(self.qpos[a:b], self.qvel[a:b]),
                               self.poses[a:b], self.keys[a:b], self.config, self.pool)
            yield "part", p, lab, {"expansions": int(lab.expansions.sum()), "busy_s": time.perf_counter() - t0}
        yield "end", {}


def label_states_sharded(specs, terrain_index, states: RestState, poses, keys, config: SearchConfig = SearchConfig(),
                         pool: int = 64, *, scale, backend: str = "native", parts: int | None = None,
                         progress: bool = False) -> Labels:
    """`label_states` on the workers `scale` names (a `search.distributed.Scale`): the N
    states cut into contiguous parts, each labelled by a worker on a backend of its own
    built from `specs`, the parts' `Labels` concatenated in order. Equal to
    ``label_states(make_backend(backend, [build_terrain(s) for s in specs]), ...)`` in one
    process, since a state's label depends only on its state, goal line and key.

    Args:
      specs: the `TerrainSpec`s of the backend's terrains (``terrain_index`` indexes them).
      terrain_index, states, poses, keys, config, pool: as `label_states` takes them.
      backend: "native" or "mjx", built on each worker.
      parts: parts the states are cut into (None: two per worker).
      progress: a bar over the states, per part finished.
    Raises `search.distributed.WorkerFailed` when a part or a worker keeps failing.
    """
    from search.distributed import compute_parts, split_ranges

    k = np.asarray(terrain_index, np.int64)
    qpos, qvel = np.asarray(states.qpos), np.asarray(states.qvel)
    poses, keys = np.asarray(poses, np.float64), np.asarray(keys, np.uint32)
    N = len(k)
    if len(qpos) != N or len(qvel) != N or poses.shape != (N, 3) or keys.shape != (N, 2):
        raise ValueError(f"label_states_sharded: expected {N} states, (N, 3) poses and (N, 2) keys; got "
                         f"{len(qpos)}, {poses.shape} and {keys.shape}")
    if not (isinstance(pool, int) and pool >= 1):
        raise ValueError(f"pool: expected an integer >= 1, got {pool!r}")
    if N == 0:
        return Labels.concatenate([])
    ranges = split_ranges(N, scale, parts)
    specs = list(specs)

    def kwargs(backend_kw: dict) -> dict:
        return {"specs": specs, "backend": backend, "backend_kw": backend_kw, "terrain_index": k, "qpos": qpos,
                "qvel": qvel, "poses": poses, "keys": keys, "config": config, "pool": pool, "ranges": ranges}

    out = compute_parts(f"{__name__}:_LabelTask", kwargs, {p: b - a for p, (a, b) in enumerate(ranges)}, scale,
                        mjx=backend == "mjx", what="labels", unit="state", progress=progress)
    return Labels.concatenate(out[p] for p in range(len(ranges)))


def _searches(searches) -> int:
    if isinstance(searches, bool) or not (isinstance(searches, (int, np.integer)) and searches >= 1):
        raise ValueError(f"searches: expected an integer >= 1, got {searches!r}")
    return int(searches)


def repeat_keys(keys, searches: int) -> np.ndarray:
    """(R*N, 2) uint32 the keys of R searches of each of N states, repeat-major (state j's
    repeat r at ``r*N + j``): repeat 0 is ``keys`` itself, repeat r >= 1
    ``fold_in(fold_in(key, REPEAT_SALT), r)`` (the salt keeps them apart from the keys the
    search derives by folding node ids into its key; `search.keys.fold_in`, bit for bit
    JAX's ``jax.random.fold_in``).

    Args:
      keys: (N, 2) uint32 one key per state (`label_keys`).
      searches: R >= 1.
    """
    R = _searches(searches)
    keys = np.asarray(keys, np.uint32)
    if keys.ndim != 2 or keys.shape[1] != 2:
        raise ValueError(f"keys: expected (N, 2) uint32 keys, got shape {keys.shape}")
    s0, s1 = fold_in(keys[:, 0], keys[:, 1], np.full(len(keys), REPEAT_SALT, np.uint32))
    more = [np.stack(fold_in(s0, s1, np.full(len(keys), r, np.uint32)), axis=1) for r in range(1, R)]
    return np.concatenate([keys, *more]).astype(np.uint32).reshape(R * len(keys), 2)


def repeat_searches(searches: int, terrain_index, states: RestState, poses, keys):
    """(terrain_index (R*N,), states (R*N), poses (R*N, 3), keys (R*N, 2)): the inputs of R
    searches of each of N states for one `label_states` (or `label_states_sharded`) call,
    repeat-major, keys from `repeat_keys`; R = 1 gives the inputs back unchanged."""
    R = _searches(searches)
    if R == 1:
        return terrain_index, states, poses, keys
    st = RestState(np.tile(np.asarray(states.qpos), (R, 1)), np.tile(np.asarray(states.qvel), (R, 1)))
    return (np.tile(np.asarray(terrain_index, np.int64), R), st, np.tile(np.asarray(poses, np.float64), (R, 1)),
            repeat_keys(keys, R))


def majority_of(labels: Labels, searches: int) -> Labels:
    """The majority labels of N states from the `Labels` of their R*N searches (repeat-major,
    as `repeat_searches` orders them). Each state's R outcomes (a first action, or "no path")
    vote; the outcome of more than R/2 of them wins:
    - an action: the label, with the cost, footprint and weight of the first search that
      chose it;
    - no path: no label, with the status of the first search that found none;
    - none (a tie): no label, status "tie" (action -1, cost -1, footprint NaN, weight 0).
    ``expansions`` is the R searches' sum, ``agreement`` the winning (or, for a tie, the
    largest) share of the R votes. R = 1 gives ``labels`` back unchanged.

    Args:
      labels: `Labels` of R*N searches.
      searches: R >= 1.
    Returns `Labels` of the N states.
    """
    R = _searches(searches)
    if R == 1:
        return labels
    if len(labels) % R:
        raise ValueError(f"majority_of: expected R*N labels for R = {R}, got {len(labels)}")
    N = len(labels) // R
    votes = labels.action.reshape(R, N)
    counts = np.stack([np.sum(votes == v, axis=0) for v in range(-1, N_ACTIONS)])  # (9, N): no path, actions 0..7
    top = counts.max(axis=0) if N else np.zeros(0, np.int64)
    win = (counts.argmax(axis=0) - 1 if N else np.zeros(0, np.int64)).astype(np.int32)
    tie = 2 * top <= R
    first = np.argmax(votes == win[None, :], axis=0)  # the first search with the winning outcome
    out = labels.take(first * N + np.arange(N))
    return Labels(action=np.where(tie, -1, out.action).astype(np.int32),
                  status=np.where(tie, "tie", out.status),
                  footprint=np.where(tie, math.nan, out.footprint),
                  cost=np.where(tie, -1, out.cost).astype(np.int32),
                  goal_x=out.goal_x,
                  expansions=labels.expansions.reshape(R, N).sum(axis=0).astype(np.int64),
                  weight=np.where(tie, 0.0, out.weight),
                  agreement=top / R)


def majority_labels(backend, terrain_index, states: RestState, poses, keys, searches: int, config: SearchConfig,
                    pool: int, progress: bool = False) -> Labels:
    """The denoised labels of N states: R searches of each under independent keys
    (`repeat_keys`), all in one `label_states` batch, then their majority (`majority_of`).
    R = 1 is exactly ``label_states(backend, terrain_index, states, poses, keys, config, pool)``.

    Args:
      backend, terrain_index, states, poses, keys, config, pool, progress: as `label_states`
        takes them (keys: (N, 2), each state's own key; pool: searches in flight at once,
        of the R*N).
      searches: R >= 1, searches per state.
    Returns `Labels` of the N states, in order.
    """
    R = _searches(searches)
    return majority_of(label_states(backend, *repeat_searches(R, terrain_index, states, poses, keys), config, pool,
                                    progress=progress), R)


def agreement_counts(labels: Labels, searches: int) -> dict:
    """{"searches": R, "states", "unanimous" (all R agree), "majority" (a strict majority, not
    unanimous), "tie", "agreement" (mean share of the R searches agreeing with the
    majority, over the states)} of majority labels (`majority_of`) for reports."""
    R = _searches(searches)
    votes = np.rint(np.asarray(labels.agreement, np.float64) * R).astype(np.int64)
    tie = labels.status == "tie"
    return {"searches": R, "states": len(labels), "unanimous": int(np.sum(votes == R)),
            "majority": int(np.sum(~tie & (votes < R))), "tie": int(tie.sum()),
            "agreement": float(np.mean(labels.agreement)) if len(labels) else math.nan}
