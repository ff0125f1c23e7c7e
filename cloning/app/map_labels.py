"""DAgger labels from the A* on the robot's own map (issue 38, `DaggerConfig.labeller` "map_astar").

The ground-truth instructor (`search.labels`) labels a visited state by searching in the
simulator from that exact state, on the true terrain. This labeller instead asks the A* on
the robot's own map (`cloning.evaluate.map_astar.MapAStar`), the controller that plans on
the world model the clone's features are made from: for each of an iteration's episodes it
is fed, cycle by cycle, the frames the clone saw (the harness's sensing function with the
dataset replay's noise, `cloning.learn.dataset.frame_rng`: the stream `_rows` replays), so
its world model is the clone's, and the label of the state at cycle t is the action it
takes there.

All the iteration's episodes are planned in one batch, robot b = episode b, as the harness
drove them (a robot plans at cycle t while its episode had not ended), so the map A*'s
search keys (`search.oracle.oracle_keys`: its seed, the cycle, the robot) and its maps are
those it would have had driving beside the clone; the labels made during the episodes (the
beta mixture, `MapMixed`) are the same labels as those made afterwards (`label_episodes`).
Its seed is the iteration's seed (`DaggerConfig.seed` x 1000 + i).

The planner: `MapAStar`'s defaults (flat unknown blocks, the A* oracle's ladder of a 1 m
search of 150 node expansions then 0.4 m of 50, best progress 0.15 m), its world model and
camera those of the run's dataset (`DatasetConfig.features`, ``.sensors``), planning on
the native backend whatever the run's backend.

`search.labels.Labels` of the states, as the instructor's: action the first action of the
path found (-1 where every rung of the ladder failed, i.e. the map A* falls back to its
fallback action, or where it did not plan: no usable frame); status "found", "budget" or
"exhausted" (the last rung's), or "unplanned" (no search ran); footprint the found
search's footprint on the map (m, how far ahead its search tree reached; NaN without a
path); cost the path's actions (of the rung that found it: 1 m or 0.4 m); goal_x that
rung's goal line; expansions the node expansions of every rung run; weight the VIPER
weight of the found search (`search.labels.choice_weight`, on the map's rollouts).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from cloning.evaluate.map_astar import MapAStar
from cloning.learn.imitation import beta_draws
from search.labels import Labels, choice_weight

__all__ = ["MapMixed", "label_episodes", "map_planner", "planner_inputs", "step_labels"]


def map_planner(dataset_config, seed: int) -> MapAStar:
    """The map A* that labels (module docstring): `MapAStar`'s defaults, the world model and
    camera of `dataset_config` (`cloning.learn.dataset.DatasetConfig`), search keys of `seed`."""
    from search.oracle import OracleConfig

    return MapAStar(oracle=OracleConfig(seed=int(seed)), feature_params=dataset_config.features,
                    sensor_params=dataset_config.sensors, name="A* on its map (labeller)")


def planner_inputs(planner: MapAStar) -> dict:
    """What the labels depend on of the planner (a stage fingerprint's part): its map and search settings."""
    return {"map": planner.map.to_dict(), "oracle": planner.oracle.to_dict(), "backend": planner.backend}


def _label_of(found) -> Labels:
    """One state's `Labels` from the planner's (last rung's result, rungs, expansions), or None (no search)."""
    if found is None:
        return Labels(np.array([-1], np.int32), np.array(["unplanned"]), np.array([math.nan]), np.array([-1], np.int32),
                      np.array([math.nan]), np.zeros(1, np.int64), np.zeros(1))
    res, _rungs, spent = found
    ok = bool(res.found and len(res.actions))
    return Labels(np.array([int(res.actions[0]) if ok else -1], np.int32),
                  np.array([res.status if (ok or res.status != "found") else "exhausted"]),
                  np.array([float(res.footprint[0]) if ok else math.nan]), np.array([res.cost if ok else -1], np.int32),
                  np.array([float(res.goal_x)]), np.array([int(spent)], np.int64),
                  np.array([choice_weight(res) if ok else 0.0]))


def step_labels(planner: MapAStar, state, obs, robots) -> tuple[Labels, np.ndarray, object]:
    """One control cycle of the map A*: (the `Labels` of robots (n,) in order, its actions (B,)
    int32, its new state). obs: `cloning.evaluate.controllers.Observation` with the frames."""
    actions, state, found = planner.plan(state, obs)
    return Labels.concatenate([_label_of(found.get(int(b))) for b in robots]), actions, state


def label_episodes(planner: MapAStar, sense, res, ep, cyc, corridors, progress: bool = False) -> Labels:
    """The map A*'s labels of the visited states (module docstring).

    Args:
      planner: the `MapAStar` (`map_planner`).
      sense: the harness's sensing function the episodes were driven with
        (`cloning.evaluate.cloned.make_sensor`; episode b on terrain b).
      res: the episodes' `cloning.evaluate.harness.EpisodeResults` (N episodes, states recorded).
      ep, cyc: (V,) episode and control cycle of each visited state (`dagger.visited_states`).
      corridors: (N, 2) corridor y_min, y_max (m) of each episode's terrain.
      progress: a tqdm bar over the cycles.
    Returns `Labels` of the V states, in order.
    """
    from tqdm import tqdm

    from cloning.evaluate.controllers import Observation

    steps = np.asarray(res.steps, np.int64)
    N = len(steps)
    state, got = planner.reset(N), {}
    k = np.arange(N)
    for t in tqdm(range(int(steps.max()) if N else 0), desc="map labels", unit="cycle", disable=not progress):
        active = np.flatnonzero(steps > t)
        qpos = res.qpos[:, t].copy()
        qpos[steps <= t] = qpos[active[0]]  # ended episodes: not sensed (any finite state serves)
        frames = sense(k, qpos, t, active)
        lab, _, state = step_labels(planner, state, Observation(res.poses[:, t], corridors, frames, step=t), active)
        for j, b in enumerate(active):
            got[(int(b), t)] = lab.take([j])
    return Labels.concatenate([got[(int(e), int(c))] for e, c in zip(ep, cyc)])


@dataclasses.dataclass(frozen=True, eq=False)
class MapMixed:
    """The clone driving, the map A*'s action executed with probability beta (the draws of
    `cloning.learn.imitation.beta_draws`, as with the instructor). The map A* plans every
    cycle on the frames the clone sees; its labels are kept in ``record``: (robot, cycle) ->
    one-state `Labels` (the labels `label_episodes` gives afterwards)."""

    clone: object  # cloning.evaluate.cloned.ClonedController
    planner: MapAStar
    terrain_id: np.ndarray  # (B,) training-family ids
    seed: int
    beta: float
    record: dict = dataclasses.field(default_factory=dict)
    name: str = "DAgger (mixed, map A*)"
    needs_frames: bool = True

    def reset(self, batch: int):
        self.record.clear()
        return self.clone.reset(batch), self.planner.reset(batch)

    def act(self, state, obs):
        clone_state, plan_state = state
        actions, clone_state = self.clone.act(clone_state, obs)
        active = np.flatnonzero([f is not None for f in obs.frames])
        if len(active) == 0:
            return actions, (clone_state, plan_state)
        t = int(obs.step)
        lab, _, plan_state = step_labels(self.planner, plan_state, obs, active)
        for j, b in enumerate(active):
            self.record[(int(b), t)] = lab.take([j])
        take = (beta_draws(self.seed, self.terrain_id[active], t) < self.beta) & lab.labelled
        actions = np.array(actions, np.int32)
        actions[active[take]] = lab.action[take]
        return actions, (clone_state, plan_state)

    def plain_actions(self, state):
        return self.clone.plain_actions(state[0])

    def labels(self, ep, cyc) -> Labels:
        """The recorded labels of the visited states (ep, cyc) (V,), in order."""
        return Labels.concatenate([self.record[(int(e), int(c))] for e, c in zip(ep, cyc)])
