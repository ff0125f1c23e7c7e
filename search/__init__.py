"""search: the planners. The autonomous instructor (batched A* over teleported rollouts),
its traces and batch runs (in one process, or on Ray / local workers: `search.distributed`),
the A* oracle, and the Default MDP baseline."""

from search.astar import SearchConfig, SearchResult, astar, drive, search
from search.default_mdp import DefaultMDP
from search.distributed import Scale, WorkerFailed
from search.instructor import Demonstration, InstructorConfig, instruct, instructor_key, replay, run_instructor
from search.traces import TRACE_VERSION, Episode, read_traces, write_traces

__all__ = [
    "SearchConfig", "SearchResult", "astar", "drive", "search",
    "DefaultMDP",
    "Scale", "WorkerFailed",
    "Demonstration", "InstructorConfig", "instruct", "instructor_key", "replay", "run_instructor",
    "TRACE_VERSION", "Episode", "read_traces", "write_traces",
]
