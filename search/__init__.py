"""search: the autonomous instructor (batched A* over teleported rollouts), traces, batch runs."""

from search.astar import SearchConfig, SearchResult, astar, drive, search
from search.instructor import Demonstration, InstructorConfig, instruct, instructor_key, replay, run_instructor
from search.traces import TRACE_VERSION, Episode, read_traces, write_traces

__all__ = [
    "SearchConfig", "SearchResult", "astar", "drive", "search",
    "Demonstration", "InstructorConfig", "instruct", "instructor_key", "replay", "run_instructor",
    "TRACE_VERSION", "Episode", "read_traces", "write_traces",
]
