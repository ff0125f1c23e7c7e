"""The stepfield dash: batched evaluation episodes on held-out terrains (numpy harness).

An episode: a random Irregular sequence of three fields with flat ground at either end,
the robot teleported to the start pose, a fixed corridor and direction (+x), one atomic
action per control cycle until the robot reaches the far end of the corridor
(success), flips, leaves the corridor, becomes stuck, or spends the step budget.

*Stuck* for an episode means no progress: the chassis moved less than
`EpisodeConfig.stuck_distance` over the last `stuck_window` cycles. A single action that
does not move the robot is not a failure; the Robot Stuck rule exists to recover from it.

Evaluation terrains come from seeds disjoint from every training seed;
`check_disjoint` refuses overlap.
"""

from __future__ import annotations

import dataclasses
import enum
from typing import Sequence

import numpy as np

from cloning.evaluate.controllers import Controller, Observation
from emu_mjx.sim import Outcome

__all__ = [
    "EpisodeConfig",
    "EpisodeResults",
    "EpisodeOutcome",
    "FAILURES",
    "SUCCESS",
    "run_episodes",
    "check_disjoint",
    "terrain_seeds",
    "episode_keys",
]



class EpisodeOutcome(enum.IntEnum):
    """How an evaluation episode ended: the run outcomes of the simulator
    (`emu_mjx.Outcome`, same codes; 0 = still going) and the spent step budget.

    `EpisodeResults.outcome` holds the ``label`` strings; the JAX episode loop the codes.
    """

    GOING = Outcome.GOING
    GOAL = Outcome.GOAL
    FLIPPED = Outcome.FLIPPED
    STUCK = Outcome.STUCK
    LEFT_CORRIDOR = Outcome.LEFT_CORRIDOR
    BUDGET = max(Outcome) + 1

    @property
    def label(self) -> str:
        """The outcome's name in results, reports and JSON: "goal", "flipped", ... ."""
        return self.name.lower()


SUCCESS = EpisodeOutcome.GOAL.label
FAILURES = tuple(o.label for o in (EpisodeOutcome.FLIPPED, EpisodeOutcome.STUCK, EpisodeOutcome.LEFT_CORRIDOR,
                                   EpisodeOutcome.BUDGET))


@dataclasses.dataclass(frozen=True)
class EpisodeConfig:
    """Static settings of the stepfield dash.

    Attributes:
      step_budget: control cycles before an episode counts as failed ("budget").
      stuck_window, stuck_distance: no-progress rule for "stuck" (cycles, m).
      seed: seed of the per-step simulator keys (stochastic friction and motor gains).
    """

    step_budget: int = 60
    stuck_window: int = 8
    stuck_distance: float = 0.05
    seed: int = 0


@dataclasses.dataclass(frozen=True)
class EpisodeResults:
    """Episodes of one controller. outcome: (N,) strings in {"goal", *FAILURES};
    steps: (N,) cycles used; poses: (N, T+1, 3) x, y, yaw per cycle (NaN after the end);
    actions: (N, T) int (-1 after the end); plain_actions: (N, T) int, the action the
    controller would have taken without its Robot Stuck rule (argmax P(a|s); -1 after the
    end), or None for controllers without the rule; qpos (N, T+1, 11), qvel (N, T+1, 10):
    the simulator's rest state before each cycle (NaN after the end), with
    ``record_states`` only (else None)."""

    controller: str
    outcome: np.ndarray
    steps: np.ndarray
    poses: np.ndarray
    actions: np.ndarray
    plain_actions: np.ndarray | None = None
    qpos: np.ndarray | None = None
    qvel: np.ndarray | None = None

    @property
    def n(self) -> int:
        return int(len(self.outcome))

    @property
    def successes(self) -> int:
        return int(np.sum(self.outcome == SUCCESS))

    def breakdown(self) -> dict:
        return {k: int(np.sum(self.outcome == k)) for k in (SUCCESS, *FAILURES)}

    @staticmethod
    def concatenate(parts) -> "EpisodeResults":
        """The episodes of `parts` (results of one controller, same step budget) in order."""
        parts = list(parts)
        if not parts:
            raise ValueError("parts: expected the results of at least one batch of episodes")
        fields = [f.name for f in dataclasses.fields(EpisodeResults)][1:]
        out = {}
        for name in fields:
            arrays = [getattr(p, name) for p in parts]
            if any((a is None) != (arrays[0] is None) for a in arrays):
                raise ValueError(f"parts: {name} recorded in some parts only")
            out[name] = None if arrays[0] is None else np.concatenate(arrays)
        return EpisodeResults(parts[0].controller, **out)


def episode_keys(seed: int, step: int, idx) -> np.ndarray:
    """The simulator's keys of episodes ``idx`` (N,) at control cycle ``step`` (10**6: the
    teleport to the start pose): (N, 2) uint32, ``fold_in(fold_in(PRNGKey(seed), step), i)``
    for each episode i, so an episode's physics noise depends only on (seed, step, i), not
    on its batch. Used by `run_episodes`, the JAX episode loop and the recordings' replay."""
    import jax

    base = jax.random.fold_in(jax.random.PRNGKey(seed), step)
    return np.asarray(jax.vmap(lambda i: jax.random.fold_in(base, i))(np.asarray(idx, np.uint32)))


def run_episodes(controller: Controller, backend, terrain_index: Sequence[int], config: EpisodeConfig = EpisodeConfig(),
                 *, sense=None, progress: bool = False, record_states: bool = False,
                 first_episode: int = 0) -> EpisodeResults:
    """Run one episode per entry of `terrain_index` (indices into `backend.terrains`).

    Args:
      controller: batched controller (`cloning.evaluate.controllers.Controller`).
      backend: a simulation backend whose terrains are the evaluation terrains.
      terrain_index: (N,) terrain of each episode.
      config: episode settings.
      sense: for controllers with `needs_frames`, a function (terrain_index (N,), qpos (N, 11),
        step, active (n,)) -> N sensor frames, None where not active (`cloning.evaluate.cloned.make_sensor`).
      progress: show a tqdm bar over the episodes, advanced as each one ends, with the
        successes so far.
      record_states: keep every cycle's rest state (`EpisodeResults.qpos`, ``qvel``): the
        states a DAgger iteration has its instructor label.
      first_episode: these are episodes first_episode, first_episode + 1, ... of a larger
        run: episode b draws the simulator keys of episode first_episode + b of that run, so
        its shards [a, b) give that run's episodes (`cloning.evaluate.sharded`; `sense` must
        draw that episode's noise too). 0: a run of its own.
    """
    k = np.asarray(terrain_index, np.int64)
    N, T = len(k), config.step_budget
    if controller.needs_frames and sense is None:
        raise ValueError(f"sense: controller {controller.name!r} needs sensor frames; pass a sensing function")
    tb = backend.terrains
    starts, x_end = tb.starts[k], tb.x_end[k]
    if not (isinstance(first_episode, (int, np.integer)) and first_episode >= 0):
        raise ValueError(f"first_episode: expected an integer >= 0, got {first_episode!r}")
    idx = np.arange(N)
    rest = backend.teleport(k, starts, episode_keys(config.seed, 10**6, first_episode + idx))
    qpos, qvel = np.array(rest.state.qpos), np.array(rest.state.qvel)
    poses = np.full((N, T + 1, 3), np.nan)
    poses[:, 0] = rest.pose
    states = (np.full((N, T + 1, 11), np.nan), np.full((N, T + 1, 10), np.nan)) if record_states else None
    if states is not None:
        states[0][:, 0], states[1][:, 0] = qpos, qvel
    actions = np.full((N, T), -1, np.int32)
    explain = getattr(controller, "plain_actions", None)  # controllers with a Robot Stuck rule
    plain = np.full((N, T), -1, np.int32) if explain is not None else None
    outcome = np.array([""] * N, dtype=object)
    steps = np.zeros(N, np.int32)
    state = controller.reset(N)
    from tqdm import tqdm

    from emu_mjx.sim import RestState

    bar = tqdm(total=N, desc=controller.name, unit="episode", disable=not progress)
    for t in range(T):
        active = np.flatnonzero(outcome == "")
        if len(active) == 0:
            break
        frames = sense(k, qpos, t, active) if controller.needs_frames else None
        obs = Observation(pose=poses[:, t].copy(), corridor=tb.corridors[k], frames=frames, step=t,
                          states=RestState(qpos.copy(), qvel.copy()), terrain_index=k)
        a, state = controller.act(state, obs)
        a = np.asarray(a, np.int32)
        res = backend.run_actions(k[active], RestState(qpos[active], qvel[active]), a[active],
                                  episode_keys(config.seed, t, first_episode + active), goal_x=x_end[active])
        qpos[active], qvel[active] = res.state.qpos, res.state.qvel
        poses[active, t + 1] = res.pose
        if states is not None:
            states[0][active, t + 1], states[1][active, t + 1] = res.state.qpos, res.state.qvel
        actions[active, t] = a[active]
        if plain is not None:
            plain[active, t] = np.asarray(explain(state), np.int32)[active]
        steps[active] = t + 1
        code = res.outcome
        for end in (EpisodeOutcome.GOAL, EpisodeOutcome.FLIPPED, EpisodeOutcome.LEFT_CORRIDOR):
            outcome[active[code == end]] = end.label
        if t + 1 >= config.stuck_window:
            moved = np.hypot(*(poses[active, t + 1, :2] - poses[active, t + 1 - config.stuck_window, :2]).T)
            no_progress = (moved < config.stuck_distance) & (outcome[active] == "")
            outcome[active[no_progress]] = EpisodeOutcome.STUCK.label
        _count_finished(bar, outcome)
    outcome[outcome == ""] = EpisodeOutcome.BUDGET.label
    _count_finished(bar, outcome)
    bar.close()
    return EpisodeResults(controller.name, outcome.astype(str), steps, poses, actions, plain,
                          *(states if states is not None else (None, None)))


def _count_finished(bar, outcome: np.ndarray) -> None:
    """Advance the tqdm `bar` to the episodes that have ended (outcome (N,) strings, ""
    while going), with the successes so far as its postfix."""
    done = int(np.sum(outcome != ""))
    if not bar.disable and done > bar.n:
        bar.set_postfix(goal=int(np.sum(outcome == SUCCESS)), refresh=False)
        bar.update(done - bar.n)


def terrain_seeds(specs) -> set[int]:
    """Every seed a set of terrain specs was generated from (sequences and their fields)."""
    out = set()
    for s in specs:
        out.add(int(s.seed))
        for f in getattr(s, "fields", ()):
            out.add(int(f.seed))
    return out


def check_disjoint(train_specs, eval_specs) -> None:
    """Refuse evaluation terrains that share a seed or a field with training terrains."""
    train, ev = terrain_seeds(train_specs), terrain_seeds(eval_specs)
    shared = train & ev
    train_fields = {f.to_json() for s in train_specs for f in (getattr(s, "fields", ()) or (s,))}
    same_fields = [f for s in eval_specs for f in (getattr(s, "fields", ()) or (s,)) if f.to_json() in train_fields]
    if shared or same_fields:
        raise ValueError(
            f"evaluation terrains overlap the training terrains: {len(shared)} shared seeds "
            f"(e.g. {sorted(shared)[:3]}), {len(same_fields)} identical fields; draw them from another seed"
        )
