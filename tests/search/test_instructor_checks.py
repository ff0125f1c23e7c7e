"""Conformance checks every registered instructor passes (`search.instructors`), in the
manner of scikit-learn's estimator checks: each check is a plain function of an
instructor's name, the instructor and its two episodes, run here for every entry of
`INSTRUCTORS` (the built-in ones: "autonomous", "oracle", "map_astar", "human" with a
scripted person) and for an instructor registered at test time.

An instructor must: be registered under its name, which its episodes carry and the trace
format accepts; record the terrain_id, seed and terrain spec it was given; start at the
terrain's start pose and give steps whose arrays agree in shape, step to step; give the
same steps for the same arguments; and round-trip through the trace files. The registry
must refuse a bad name, a taken one and an object that is not an instructor, and name the
registered ones when asked for an unknown one.

All on one tiny terrain (the "small" kind's 0.3 m stepfield) on native MuJoCo, with small
search budgets and step limits (`QUICK`).
"""

import dataclasses

import numpy as np
import pytest

import cloning.console.session  # noqa: F401  (registers "human")
import cloning.evaluate  # noqa: F401  (registers "map_astar")
import search  # noqa: F401  (registers "autonomous" and "oracle")
from cloning.console.session import ConsoleConfig, HumanInstructor
from cloning.evaluate.map_astar import MapAStar
from emu_mjx import ACTION_NAMES, TerrainSpec, build_terrain, make_backend, stepfield_spec
from search.instructor import InstructorConfig
from search.instructors import (
    INSTRUCTORS,
    Instructor,
    instructor,
    register_instructor,
    registered_instructors,
    trace_instructors,
    unregister_instructor,
)
from search.oracle import OracleConfig, control_episode
from search.traces import Episode, read_traces, table_to_episodes, write_traces

SPEC = stepfield_spec(nx=3, ny=11, levels=2, seed=3, flat_after=0.4)  # a "small" one (emu_mjx.stepfields.draw_small)
TERRAIN_ID, SEED = 2, 5
FORWARD = ACTION_NAMES.index("forward")
LADDER = ((1.0, 20), (0.4, 10))  # the oracle's ladder with small budgets
STEP_FIELDS = ("qpos", "qvel", "pose", "next_pose", "action", "outcome", "footprint", "run", "goal_x", "key")


def always_forward(frame):
    """The scripted person: forward whatever the frame shows."""
    return FORWARD


# settings that make an episode quick (the checks test the protocol, not the driving), as
# sklearn's _set_checking_parameters does; any other instructor runs as registered
QUICK = {
    "autonomous": lambda inst, out: dataclasses.replace(
        inst, config=InstructorConfig(search=dataclasses.replace(inst.config.search, max_expansions=150))),
    "oracle": lambda inst, out: dataclasses.replace(
        inst, max_steps=12, config=dataclasses.replace(inst.config, ladder=LADDER)),
    "map_astar": lambda inst, out: dataclasses.replace(
        inst, max_steps=12, sensor_cell=0.01, controller=MapAStar(oracle=OracleConfig(ladder=LADDER), nthread=1)),
    "human": lambda inst, out: dataclasses.replace(
        inst, choose=always_forward, config=ConsoleConfig(out=str(out), max_steps=12)),
}


def demonstrations(inst: Instructor) -> tuple[Episode, Episode]:
    """The instructor's episode on SPEC, twice with the same arguments."""
    return tuple(inst.demonstrate(SPEC, terrain_id=TERRAIN_ID, seed=SEED) for _ in range(2))


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """name -> (the quick instructor, its two episodes), each run once per module."""
    cache = {}

    def get(name: str):
        if name not in cache:
            inst = QUICK.get(name, lambda i, out: i)(instructor(name), tmp_path_factory.mktemp(f"{name}-out"))
            cache[name] = inst, demonstrations(inst)
        return cache[name]

    return get


# ------------------------------------------------------------------------------ the checks


def check_registered(name: str, inst, episodes, tmp_path) -> None:
    """Registered under its own name; the trace format accepts that name."""
    assert isinstance(instructor(name), Instructor) and instructor(name).name == name == inst.name
    assert name in registered_instructors() and name in trace_instructors()


def check_records_its_arguments(name: str, inst, episodes, tmp_path) -> None:
    """The episode carries the instructor's name, the terrain_id, seed and spec given, and
    an end status."""
    for e in episodes:
        assert isinstance(e, Episode) and e.instructor == name
        assert (e.terrain_id, e.seed) == (TERRAIN_ID, SEED)
        assert TerrainSpec.from_json(e.terrain_spec) == SPEC and e.terrain_seed == SPEC.seed
        assert isinstance(e.status, str) and e.status not in ("", "incomplete")
        assert isinstance(e.stats, dict)


def check_steps_are_consistent(name: str, inst, episodes, tmp_path) -> None:
    """S >= 1 steps: qpos (S, 11), qvel (S, 10), pose and next_pose (S, 3), the rest (S,) and
    key (S, 2) uint32; actions 0..7; the first pose is the terrain's start pose, each step
    starts where the last one ended, and no goal line lies past the corridor's far end."""
    e, terrain = episodes[0], build_terrain(SPEC)
    S = e.steps
    assert S >= 1
    shapes = {"qpos": (S, 11), "qvel": (S, 10), "pose": (S, 3), "next_pose": (S, 3), "key": (S, 2)}
    for field in STEP_FIELDS:
        assert np.asarray(getattr(e, field)).shape == shapes.get(field, (S,)), field
    assert np.asarray(e.key).dtype == np.uint32
    assert np.all((np.asarray(e.action) >= 0) & (np.asarray(e.action) < len(ACTION_NAMES)))
    np.testing.assert_allclose(e.pose[0, :2], terrain.start[:2], atol=0.05)  # teleported, then settled
    np.testing.assert_allclose(e.pose[1:], e.next_pose[:-1], atol=1e-9)
    assert np.all(np.asarray(e.goal_x) <= terrain.corridor.x_end + 1e-9)
    if e.solved:
        assert e.next_pose[-1, 0] >= terrain.corridor.x_end - 1e-6


def check_same_arguments_same_steps(name: str, inst, episodes, tmp_path) -> None:
    """Two episodes with the same arguments: the same status and the same steps."""
    a, b = episodes
    assert a.status == b.status and a.steps == b.steps
    for field in STEP_FIELDS:
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)


def check_trace_round_trip(name: str, inst, episodes, tmp_path) -> None:
    """Written with `write_traces` and read back: the same episode (the in-memory ``runs`` aside)."""
    e = episodes[0]
    (back,) = table_to_episodes(read_traces(write_traces(tmp_path / f"{name}.parquet", [e])))
    assert (back.instructor, back.terrain_id, back.seed, back.status) == (name, TERRAIN_ID, SEED, e.status)
    assert back.terrain_spec == e.terrain_spec and back.terrain_seed == e.terrain_seed and back.stats == e.stats
    for field in STEP_FIELDS:
        np.testing.assert_array_equal(getattr(back, field), getattr(e, field), err_msg=field)


CHECKS = (check_registered, check_records_its_arguments, check_steps_are_consistent, check_same_arguments_same_steps,
          check_trace_round_trip)


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
@pytest.mark.parametrize("name", registered_instructors())
def test_every_registered_instructor_conforms(name, check, runs, tmp_path):
    inst, episodes = runs(name)
    check(name, inst, episodes, tmp_path)


def test_the_built_in_instructors_are_registered():
    assert {"autonomous", "oracle", "map_astar", "human"} <= set(registered_instructors())


def test_the_registered_human_needs_a_person(tmp_path):
    with pytest.raises(ValueError, match="a person"):
        instructor("human").demonstrate(SPEC)
    with pytest.raises(ValueError, match="action index"):
        HumanInstructor(choose=lambda frame: "jump", config=ConsoleConfig(out=str(tmp_path))).demonstrate(SPEC)


# ------------------------------------------------------------------------------ the registry


@dataclasses.dataclass(frozen=True)
class Straight:
    """An instructor of the test's own: forward every step (`control_episode`), at most 8 steps."""

    name: str = "straight_ahead"

    def demonstrate(self, spec, *, terrain_id: int = 0, seed: int = 0) -> Episode:
        terrain = build_terrain(spec)
        return control_episode(self.name, lambda t, state, pose: FORWARD, make_backend("native", [terrain]), terrain,
                               terrain_id=terrain_id, seed=seed, max_steps=8)


def test_the_registry_refuses_bad_instructors():
    with pytest.raises(ValueError, match="lower case"):
        register_instructor(Straight(name="Straight-Ahead"))
    with pytest.raises(ValueError, match="lower case"):
        register_instructor(Straight(name=""))
    with pytest.raises(ValueError, match="registered already"):
        register_instructor(Straight(name="oracle"))
    with pytest.raises(ValueError, match="expected an Instructor"):
        register_instructor(object())
    with pytest.raises(ValueError, match="expected an Instructor"):
        register_instructor(lambda spec: None)
    assert "oracle" in INSTRUCTORS and instructor("oracle").name == "oracle"  # untouched by the refusals
    with pytest.raises(ValueError, match="unknown instructor 'nope'") as err:
        instructor("nope")
    assert all(repr(n) in str(err.value) for n in registered_instructors())


def test_an_instructor_registered_here_conforms_and_its_traces_are_valid_while_registered(tmp_path):
    inst = Straight()
    assert inst.name not in trace_instructors()
    register_instructor(inst)
    try:
        assert registered_instructors()[-1] == inst.name and inst.name in trace_instructors()
        episodes = demonstrations(inst)
        for check in CHECKS:
            check(inst.name, inst, episodes, tmp_path)
        path = write_traces(tmp_path / "straight.parquet", [episodes[0]])
    finally:
        unregister_instructor(inst.name)
    assert inst.name not in INSTRUCTORS and inst.name not in trace_instructors()
    with pytest.raises(ValueError, match="straight_ahead"):  # its traces need it registered, as a kind's specs do
        table_to_episodes(read_traces(path))
