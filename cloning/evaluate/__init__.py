"""Evaluation: the controller interface and the cloned controller, episodes on held-out
terrains (numpy harness; whole episodes inside JAX for MJX), statistics and the report
(`report.write_report`, from its `tables`, `charts` and `recordings`)."""

from .cloned import ClonedController
from .controllers import AlwaysForward, Controller, Observation
from .harness import EpisodeConfig, EpisodeResults, check_disjoint, run_episodes
from .learner_controller import LearnerController
from .map_astar import MapAStar, MapAStarInstructor, MapConfig
from .sharded import run_episodes_sharded
from .stats import compare_success, holm, wilson_interval

__all__ = ["ClonedController", "AlwaysForward", "Controller", "Observation", "EpisodeConfig", "EpisodeResults",
           "check_disjoint", "run_episodes", "compare_success", "wilson_interval", "holm", "LearnerController",
           "MapAStar", "MapAStarInstructor", "MapConfig", "run_episodes_sharded"]
