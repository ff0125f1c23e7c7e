"""The instructors behind one protocol, and the registry they are found in.

An *instructor* drives the robot over one terrain and records what it did as a
`search.traces.Episode` (the trace format's unit): the autonomous instructor (batched A*
over teleported rollouts, `search.instructor`), the A* oracle (`search.oracle`), the A*
on the robot's own sensed map (`cloning.evaluate.map_astar`) and a person at the console
(`cloning.console.session`). Each implements `Instructor`:

* ``name``: its registry key, the ``instructor`` every episode it records carries;
* ``demonstrate(spec, *, terrain_id=0, seed=0) -> Episode``: build the terrain of the
  `emu_mjx.TerrainSpec` ``spec``, teleport the robot to its start pose and drive towards
  the corridor's far end (``build_terrain(spec).corridor.x_end``, the goal line of every
  step's rollout), one atomic action per step. Its randomness comes from ``seed`` and
  ``terrain_id`` only: the key ``fold_in(PRNGKey(seed), terrain_id)``
  (`search.instructor.instructor_key`, the console's `session_key`), whose
  ``fold_in(key, 0)`` is the teleport's. The episode records ``terrain_id``, ``seed``
  and the spec; the same arguments give the same steps.

Registry. :data:`INSTRUCTORS` maps each name to its instructor. A new instructor is one
module that defines it and calls :func:`register_instructor` at import
(docs/extending.md, "An instructor"); the built-in ones register themselves when their
module is imported: "autonomous" and "oracle" with the `search` package, "map_astar"
with `cloning.evaluate`, "human" with `cloning.console.session` (that one has no
person: its ``demonstrate`` raises until one is registered in its place with a
``choose``, `cloning.console.session.HumanInstructor`). Every registered instructor must
pass the conformance checks of tests/search/test_instructor_checks.py.

Trace files name their instructor; an episode read in a process that did not import
its module is still valid when the name is a built-in one (`BUILT_IN_INSTRUCTORS`: the
dataset reads human traces without the console), any other name must be registered
(`trace_instructors`), as a terrain kind must be to read its specs.
"""

from __future__ import annotations

import re
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from search.traces import Episode

__all__ = ["Instructor", "INSTRUCTORS", "BUILT_IN_INSTRUCTORS", "register_instructor", "unregister_instructor",
           "instructor", "registered_instructors", "trace_instructors"]

# the names of the built-in instructors: valid in every trace, their modules imported or not
BUILT_IN_INSTRUCTORS = ("autonomous", "human", "oracle", "map_astar")
_NAME = re.compile(r"[a-z][a-z0-9_]*")


@runtime_checkable
class Instructor(Protocol):
    """One instructor of the registry :data:`INSTRUCTORS` (module docstring).

    name: its key and the ``instructor`` of its episodes (lower case, digits, ``_``).
    demonstrate: ``demonstrate(spec, *, terrain_id=0, seed=0) -> Episode``, one terrain
    driven from its start pose towards the corridor's far end; ``episode.instructor ==
    name``, the same arguments give the same steps.
    """

    name: str

    def demonstrate(self, spec, *, terrain_id: int = 0, seed: int = 0) -> "Episode": ...


INSTRUCTORS: dict[str, Instructor] = {}


def register_instructor(inst: Instructor, *, replace: bool = False) -> Instructor:
    """Add ``inst`` to :data:`INSTRUCTORS` under ``inst.name`` (ValueError if the name is
    taken, unless ``replace``, or is not lower case, digits and ``_``); returns it."""
    if not isinstance(inst, Instructor):
        raise ValueError(f"register_instructor: expected an Instructor (a name and demonstrate), "
                         f"got {type(inst).__name__}")
    if not (isinstance(inst.name, str) and _NAME.fullmatch(inst.name)):
        raise ValueError(f"register_instructor: Instructor.name must be lower case letters, digits and '_', "
                         f"got {inst.name!r}")
    if not callable(inst.demonstrate):
        raise ValueError(f"register_instructor: {inst.name}: demonstrate must be a method")
    if inst.name in INSTRUCTORS and not replace:
        raise ValueError(f"register_instructor: an instructor {inst.name!r} is registered already "
                         f"(replace=True to replace it)")
    INSTRUCTORS[inst.name] = inst
    return inst


def unregister_instructor(name: str) -> Instructor:
    """Remove the instructor ``name`` from :data:`INSTRUCTORS` and return it."""
    instructor(name)
    return INSTRUCTORS.pop(name)


def instructor(name: str) -> Instructor:
    """The registered instructor ``name``; ValueError naming the registered ones otherwise."""
    if name not in INSTRUCTORS:
        raise ValueError(f"instructor: unknown instructor {name!r}; expected one of {registered_instructors()}")
    return INSTRUCTORS[name]


def registered_instructors() -> tuple[str, ...]:
    """The names of the registered instructors, in registration order."""
    return tuple(INSTRUCTORS)


def trace_instructors() -> tuple[str, ...]:
    """The names an episode may carry: the built-in ones and every registered one."""
    return BUILT_IN_INSTRUCTORS + tuple(n for n in INSTRUCTORS if n not in BUILT_IN_INSTRUCTORS)
