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
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from emu_mjx.sim import Outcome, RestState
from search.astar import FLAT_FORWARD_PROGRESS, SearchConfig, astar
from search.multiplexer import Multiplexer

__all__ = ["Labels", "choice_weight", "label_keys", "label_states", "label_states_sharded", "FATAL_COST"]

FATAL_COST = 10.0  # cycles charged for an action that ends the run (flip, corridor exit): the weights' cap


@dataclasses.dataclass(frozen=True)
class Labels:
    """The instructor's labels of N states.

    Attributes:
      action: (N,) int32 the instructor's action (0..7), -1 where its search found no path.
      status: (N,) str "found", "budget" (node budget spent) or "exhausted" (frontier empty).
      footprint: (N,) m the search's sensing footprint from the state (NaN without a path).
      cost: (N,) int32 actions of the path found (-1 without one).
      goal_x: (N,) m the goal line of each search.
      expansions: (N,) int64 node expansions of each search.
      weight: (N,) float64 the choice's weight (module docstring); 0 without a path.
    """

    action: np.ndarray
    status: np.ndarray
    footprint: np.ndarray
    cost: np.ndarray
    goal_x: np.ndarray
    expansions: np.ndarray
    weight: np.ndarray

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
