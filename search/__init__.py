"""search: the planners. The autonomous instructor (batched A* over teleported rollouts),
its traces and batch runs (in one process, or on Ray / local workers: `search.distributed`),
the A* oracle, and the Default MDP baseline."""

from search.astar import SearchConfig, SearchResult, astar
from search.default_mdp import DefaultMDP
from search.distributed import Scale, WorkerFailed
from search.instructor import AutonomousInstructor, InstructorConfig, instruct, instructor_key, replay, run_instructor
from search.instructors import INSTRUCTORS, Instructor, register_instructor, registered_instructors
from search.multiplexer import drive, search
from search.oracle import OracleInstructor
from search.traces import TRACE_VERSION, Episode, read_traces, write_traces

__all__ = [
    "SearchConfig", "SearchResult", "astar", "drive", "search",
    "DefaultMDP",
    "Scale", "WorkerFailed",
    "AutonomousInstructor", "InstructorConfig", "instruct", "instructor_key", "replay", "run_instructor",
    "INSTRUCTORS", "Instructor", "register_instructor", "registered_instructors", "OracleInstructor",
    "TRACE_VERSION", "Episode", "read_traces", "write_traces",
]
