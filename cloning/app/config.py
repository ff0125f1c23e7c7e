"""The settings of one pipeline run (`PipelineConfig`), composed of the configurations its
parts own: the instructor's search (`search.SearchConfig`), the replay (`cloning.learn.
DatasetConfig`), the Robot Stuck rule (`cloning.core.StuckParams`), the pf sweep
(`cloning.app.stuck_pf.StuckSweepConfig`) and DAgger (`cloning.app.dagger.DaggerConfig`):
each setting has its one default in the part that owns it, and a run's own choices (the
small default's 1,500 node expansions, pf 0.3) are written here as
that part's configuration. `with_settings` changes fields by name ("search.batch_nodes"),
as the command line does; `from_dict` also reads the flat files of older runs.
"""

from __future__ import annotations

import dataclasses
import math
import os
from typing import Callable

from cloning.app.dagger import DaggerConfig
from cloning.app.sim_commands import BACKENDS
from cloning.app.stuck_pf import StuckSweepConfig
from cloning.core.features import extractor
from cloning.core.stuck import StuckParams
from cloning.learn.dataset import DatasetConfig
from emu_mjx.files import FileError, read_json
from emu_mjx.sensors import SENSOR_CELL
from emu_mjx.terrain_specs import MAX_SEQUENCES, check_int
from search import InstructorConfig, SearchConfig
from search.batch import check_batch_memory, default_pool

__all__ = ["PipelineConfig", "get_setting", "load_run_config", "with_settings"]


# Settings of config files written before PipelineConfig composed its parts' configs
# (flat keys) -> where they live now ("part.field"); stuck_pf_choices / stuck_pf_terrains
# make the sweep config (`_flat_sweep`).
FLAT_KEYS = {
    "max_expansions": "search.max_expansions", "heuristic_weight": "search.heuristic_weight",
    "batch_nodes": "search.batch_nodes", "sensor_cell": "dataset.sensor_cell", "stuck_pf": "stuck.pf",
    "dagger_iterations": "dagger.iterations", "dagger_terrains": "dagger.terrains", "dagger_beta": "dagger.beta",
    "dagger_weighting": "dagger.weighting",
}
# The dataset settings a run holds; the replay's seed and backend are the run's (train_seed, backend)
DATASET_KEYS = ("sensor_cell", "chunk", "batch")
_TUPLES = ("select_fractions", "footprint", "extractors", "stuck_variants")
MAX_SEED = 2**31 - 1  # jax.random.PRNGKey's range without 64-bit integers; numpy's SeedSequence takes it too


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Sizes and seeds of one pipeline run, composed of its parts' own configurations.

    Attributes:
      train_terrains, train_seed: terrains the autonomous instructor demonstrates on.
      eval_episodes, eval_seed: held-out terrains, one episode each per controller.
      select_episodes, select_seed, select_fractions: training-size selection on the task
        (fractions of the training examples; one random subset per fraction).
      backend: "native" (CPU) or "mjx" (GPU) for the instructor, the dataset replay (JAX), DAgger and evaluation.
      step_budget: control cycles per evaluation episode.
      footprint: the paper's sensing-footprint filter (m) for training examples, or None.
      extractors: feature extractors to clone with.
      stuck_variants: evaluate each cloned tree with the Robot Stuck rule on and/or off.
      laplace: J48's leaves estimate P(a|s) with Weka's Laplace correction (``-A``:
        (n_a + 1) / (n + 8)) instead of relative frequencies, so that no action has P = 0
        and the Robot Stuck rule can leave any leaf (docs/decisions.md, "Robot Stuck").
      instruct_pool: sequences searched together (None: 4 native, 256 MJX); changes
        only speed, not the traces.
      recordings: episodes per controller written as rerun recordings (a success, then
        failures of each kind: 2 gives one success and one failure where both exist).
      oracle_episodes: held-out episodes of the A* oracle (it plans in the simulator every
        cycle: costly on a CPU, so 0 by default).
      human_dir: the human console's evaluation folder, for the Human Expert baseline
        (its terrains must be disjoint from the training terrains), or None.
      human_train_dir: the human console's demonstrations (its `train/` folder of solved
        runs): the human-instructor controllers of the paper's eight permutations are
        cloned from them (all examples; human steps have no sensing footprint). None:
        only the autonomous instructor's four permutations.
      dagger_more_data: with DAgger, also clone with as many more instructor demonstrations
        as DAgger added examples ("more data alone", `cloning.app.dagger.more_data`).
      search: the autonomous instructor's 1 m search (`search.SearchConfig`), for the
        demonstrations and DAgger's labels alike; this small run: 1,500 node expansions
        (the full size: w = 2 and K = 2, which find paths as short with far fewer
        expansions, docs/instructor.md).
      dataset: how demonstrations are replayed into examples (`cloning.learn.DatasetConfig`:
        its sensor_cell is also the cell every evaluation's range imager casts against);
        its seed and backend are the run's (train_seed; JAX on the MJX backend); its
        default cell, 1 cm, is `emu_mjx.sensors.SENSOR_CELL`.
      stuck: the Robot Stuck rule every package ships with (`cloning.core.StuckParams`);
        this run: pf 0.3 (docs/decisions.md, "Robot Stuck").
      stuck_sweep: None, or the candidates each shipped Robot Stuck tree's pf is chosen among
        (`cloning.app.stuck_pf.StuckSweepConfig`: pfs on `terrains` fresh validation
        terrains of the training family, `choose_setting`: most successes, then fewer
        stuck; never on the held-out ones); each such package is exported again with its
        choice (a pf of 1 is the rule off). Trees not shipped (the other DAgger iterations,
        "more data") keep ``stuck.pf``.
      dagger: DAgger after the plain clone of each autonomous tree (`cloning.app.dagger.
        DaggerConfig`; iterations 0: none).
    """

    train_terrains: int = 6
    train_seed: int = 11
    eval_episodes: int = 16
    eval_seed: int = 22
    select_episodes: int = 6
    select_seed: int = 33
    select_fractions: tuple[float, ...] = (0.5, 1.0)
    backend: str = "native"
    step_budget: int = 40
    footprint: tuple[float, float] | None = (0.5, 1.0)
    extractors: tuple[str, ...] = ("planes_deviations", "block_patterns")
    stuck_variants: tuple[bool, ...] = (True, False)
    laplace: bool = True
    instruct_pool: int | None = None
    recordings: int = 2
    oracle_episodes: int = 0
    human_dir: str | None = None
    human_train_dir: str | None = None
    dagger_more_data: bool = True
    search: SearchConfig = SearchConfig(max_expansions=1500)
    dataset: DatasetConfig = DatasetConfig()
    stuck: StuckParams = StuckParams(pf=0.3)
    stuck_sweep: StuckSweepConfig | None = None
    dagger: DaggerConfig = DaggerConfig()

    def __post_init__(self):
        parts = {"search": SearchConfig, "dataset": DatasetConfig, "stuck": StuckParams, "dagger": DaggerConfig}
        for name, cls in parts.items():
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"PipelineConfig.{name}: expected a {cls.__name__}, got {getattr(self, name)!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"PipelineConfig.backend: expected one of {BACKENDS}, got {self.backend!r:.60}")
        self._check_sizes()
        used = self.train_terrains + self.dagger.iterations * self.dagger.terrains
        if used > MAX_SEQUENCES:
            raise ValueError(f"PipelineConfig.dagger: the demonstrations and DAgger would use training-family terrains "
                             f"0-{used - 1}; there are {MAX_SEQUENCES} random sequences")
        if self.stuck_sweep is not None and isinstance(self.stuck_sweep, StuckSweepConfig) and \
                self.stuck_sweep.first + self.stuck_sweep.terrains > MAX_SEQUENCES:
            raise ValueError(f"PipelineConfig.stuck_sweep: validation terrains {self.stuck_sweep.first}-"
                             f"{self.stuck_sweep.first + self.stuck_sweep.terrains - 1} pass the {MAX_SEQUENCES} "
                             "random sequences")
        if self.stuck_sweep is not None:
            if not isinstance(self.stuck_sweep, StuckSweepConfig):
                raise ValueError(f"PipelineConfig.stuck_sweep: expected None or a StuckSweepConfig, "
                                 f"got {self.stuck_sweep!r}")
            used = self.train_terrains + self.dagger.iterations * self.dagger.terrains
            if used > self.stuck_sweep.first:  # known before any work; "more data"'s terrains are checked when they exist
                raise ValueError(f"PipelineConfig.stuck_sweep: the validation terrains start at training-family id "
                                 f"{self.stuck_sweep.first}, but the demonstrations and DAgger use ids 0-{used - 1}")
        if dataclasses.replace(self.dataset, sensor_cell=SENSOR_CELL, chunk=1, batch=1) != DatasetConfig(
                chunk=1, batch=1):
            raise ValueError("PipelineConfig.dataset: a run sets only sensor_cell, chunk and batch (its seed and "
                             "backend are the run's train_seed and backend; sensors and features the paper's)")
        self.dataset_config()  # the replay this run makes (JAX on MJX: its batch against memory), before any work
        for name in ("laplace", "dagger_more_data"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"PipelineConfig.{name}: expected True or False, got {getattr(self, name)!r:.60}")
        for name in ("human_dir", "human_train_dir"):
            if not (getattr(self, name) is None or isinstance(getattr(self, name), str)):
                raise ValueError(f"PipelineConfig.{name}: expected a folder name or None, got {getattr(self, name)!r:.60}")
        fp = self.footprint
        if fp is not None and not (isinstance(fp, tuple) and len(fp) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0 for v in fp)
                and fp[0] < fp[1]):
            raise ValueError(f"PipelineConfig.footprint: expected None or (near, far) m with 0 <= near < far, "
                             f"got {fp!r:.60}")

    def _check_sizes(self) -> None:
        """Counts, seeds, fractions and names in range, before any work (a bad setting once
        failed after the instructor stage, or ran to a report of zeros)."""
        for name in ("train_terrains", "eval_episodes", "step_budget"):
            check_int(getattr(self, name), f"PipelineConfig.{name}", minimum=1)
        for name in ("select_episodes", "recordings", "oracle_episodes"):
            check_int(getattr(self, name), f"PipelineConfig.{name}", minimum=0)
        for name in ("train_seed", "eval_seed", "select_seed"):
            check_int(getattr(self, name), f"PipelineConfig.{name}", minimum=0, maximum=MAX_SEED)
        if self.instruct_pool is not None:
            check_int(self.instruct_pool, "PipelineConfig.instruct_pool", minimum=1)
        # the instructor's terrains and pool against memory (an estimate of what they need),
        # then every terrain count against the random sequences there are
        check_batch_memory(self.train_terrains, self.instruct_pool or default_pool(self.backend), self.search,
                           self.backend, "PipelineConfig.train_terrains",
                           "PipelineConfig.instruct_pool and search.batch_nodes")
        for name in ("train_terrains", "eval_episodes", "select_episodes", "oracle_episodes"):
            check_int(getattr(self, name), f"PipelineConfig.{name}", minimum=0, maximum=MAX_SEQUENCES)
        if not (isinstance(self.select_fractions, tuple) and self.select_fractions and all(
                isinstance(f, (int, float)) and not isinstance(f, bool) and 0 < f <= 1 for f in self.select_fractions)):
            raise ValueError(f"PipelineConfig.select_fractions: expected fractions in (0, 1] of the training "
                             f"examples, got {self.select_fractions!r}")
        if not (isinstance(self.extractors, tuple) and self.extractors):
            raise ValueError(f"PipelineConfig.extractors: expected a non-empty tuple of names, got {self.extractors!r}")
        for name in self.extractors:
            try:
                extractor(name)
            except ValueError as e:
                raise ValueError(f"PipelineConfig.extractors: {e}") from None
        if not (isinstance(self.stuck_variants, tuple) and self.stuck_variants
                and all(isinstance(v, bool) for v in self.stuck_variants)):
            raise ValueError(f"PipelineConfig.stuck_variants: expected a non-empty tuple of True/False, "
                             f"got {self.stuck_variants!r}")

    def with_seed(self, seed: int) -> PipelineConfig:
        """Every seed of the run from one: training terrains ``seed``, held-out terrains
        ``seed + 1``, size-selection terrains ``seed + 2``, DAgger ``seed + 3`` (`emu pipeline
        --seed`). The three terrain families stay independent (each a `numpy.random.
        SeedSequence` of its own seed, checked disjoint before any work)."""
        check_int(seed, "seed", minimum=0, maximum=MAX_SEED - 3)
        return dataclasses.replace(self, train_seed=seed, eval_seed=seed + 1, select_seed=seed + 2,
                                   dagger=dataclasses.replace(self.dagger, seed=seed + 3))

    def instructor_config(self) -> InstructorConfig:
        """The autonomous instructor's settings (demonstrations and DAgger labels alike)."""
        return InstructorConfig(search=self.search)

    def dataset_config(self) -> DatasetConfig:
        """How every instructor's demonstrations are replayed into examples: on the MJX
        backend in JAX on the device (`cloning.learn.dataset`'s batched replay), else numpy;
        noise seeded by train_seed; the dataset holds the columns of the run's extractors
        (the paper's two always)."""
        return dataclasses.replace(self.dataset, seed=self.train_seed,
                                   backend="jax" if self.backend == "mjx" else "numpy", extractors=self.extractors)

    @staticmethod
    def full() -> PipelineConfig:
        """The paper's sizes: 500 held-out episodes per controller, many training terrains;
        each shipped tree's Robot Stuck pf chosen on 150 validation terrains; DAgger 3 x 100
        terrains without the beta mixture (beta 0 from iteration 1: the clone drives inside
        the JAX episode loop, docs/decisions.md "Every stage on the device"); the search's
        own defaults but w = 2, K = 2 (4,000 node expansions); 5 mm sensor cells."""
        return PipelineConfig(train_terrains=400, eval_episodes=500, select_episodes=100,
                              select_fractions=(0.1, 0.25, 0.5, 1.0), backend="mjx", step_budget=60,
                              instruct_pool=1024, recordings=3, oracle_episodes=100,
                              search=SearchConfig(heuristic_weight=2.0, batch_nodes=2),
                              dataset=DatasetConfig(sensor_cell=0.005),
                              stuck_sweep=StuckSweepConfig(pfs=(1.0, 0.5, 0.3, 0.2, 0.1)),
                              dagger=DaggerConfig(iterations=3, terrains=100, beta=()))

    @staticmethod
    def small_dagger() -> PipelineConfig:
        """`emu dagger`'s small default: the small pipeline with weighted A* (w = 2, K = 4,
        600 node expansions) for the demonstrations and the labels alike, and 2 DAgger
        iterations of 4 terrains; a few minutes on a 2-core CPU. (With the small default's
        optimal A*, a clone's off-path states cost the instructor about 1.5 s of CPU per
        label.)"""
        return PipelineConfig(search=SearchConfig(max_expansions=600, heuristic_weight=2.0, batch_nodes=4),
                              dagger=DaggerConfig(iterations=2, terrains=4))

    def to_dict(self) -> dict:
        """The settings as JSON writes them (config.json's "pipeline"): each part's under its
        name ({"search": {...}, "dataset": {sensor_cell, chunk, batch}, "stuck": {...},
        "stuck_sweep": {...} or None, "dagger": {...}})."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in _PARTS}
        return {**d, "search": self.search.to_dict(),
                "dataset": {k: getattr(self.dataset, k) for k in DATASET_KEYS}, "stuck": self.stuck.to_dict(),
                "stuck_sweep": None if self.stuck_sweep is None else dataclasses.asdict(self.stuck_sweep),
                "dagger": self.dagger.to_dict()}

    @classmethod
    def from_dict(cls, d: dict) -> PipelineConfig:
        """The configuration `to_dict` wrote (lists back to tuples), or one written before the
        parts were composed (flat keys: `FLAT_KEYS`, ``stuck_pf_choices``/``stuck_pf_terrains``);
        an unknown key is refused, a missing one takes its default."""
        if not isinstance(d, dict):
            raise ValueError(f"PipelineConfig: expected a JSON object of settings, got {type(d).__name__}")
        d = dict(d)
        flat = {FLAT_KEYS[k]: d.pop(k) for k in list(d) if k in FLAT_KEYS}
        sweep = _flat_sweep(d.pop("stuck_pf_choices", ()), d.pop("stuck_pf_terrains", None))
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - fields)
        if unknown:
            raise ValueError(f"PipelineConfig: unknown settings {unknown} (known: {', '.join(sorted(fields))}, "
                             f"and the flat keys of older files: {', '.join(sorted(FLAT_KEYS))})")
        top = {k: tuple(v) if k in _TUPLES and isinstance(v, list) else v for k, v in d.items() if k not in _PARTS}
        parts = {k: _part(k, v) for k, v in d.items() if k in _PARTS}
        if sweep is not None:
            parts["stuck_sweep"] = sweep
        return with_settings(cls(**top, **parts), flat)


_PARTS = ("search", "dataset", "stuck", "stuck_sweep", "dagger")


def _part(name: str, d):
    """One part's configuration from its JSON object (None for no sweep)."""
    if name == "stuck_sweep" and d is None:
        return None
    if not isinstance(d, dict):
        raise ValueError(f"PipelineConfig.{name}: expected a JSON object of settings, got {d!r}")
    tuples = {"dagger": ("beta", "label_footprint"), "stuck_sweep": ("pfs", "radii", "heading_tols", "extractors")}
    d = {k: tuple(v) if k in tuples.get(name, ()) and isinstance(v, list) else v for k, v in d.items()}
    if name == "dataset":
        unknown = sorted(set(d) - set(DATASET_KEYS))
        if unknown:
            raise ValueError(f"PipelineConfig.dataset: unknown settings {unknown} (known: {', '.join(DATASET_KEYS)})")
        check_types("PipelineConfig.dataset", DatasetConfig(), d)
        return DatasetConfig(**d)
    cls = {"search": SearchConfig, "stuck": StuckParams, "stuck_sweep": StuckSweepConfig, "dagger": DaggerConfig}[name]
    known = {f.name for f in dataclasses.fields(cls)}
    if set(d) - known:
        raise ValueError(f"PipelineConfig.{name}: unknown settings {sorted(set(d) - known)} "
                         f"(known: {', '.join(sorted(known))})")
    check_types(f"PipelineConfig.{name}", cls(), d)
    return cls.from_dict(d) if hasattr(cls, "from_dict") else cls(**d)


def _kind(default) -> tuple[str, Callable] | None:
    """(what a setting holds, its test) by the type of its default; None: not checked here."""
    number = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
    if isinstance(default, bool):
        return "True or False", lambda v: isinstance(v, bool)
    if isinstance(default, int):
        return "an integer", lambda v: isinstance(v, int) and not isinstance(v, bool)
    if isinstance(default, float):
        return "a number", number
    if isinstance(default, str):
        return "a string", lambda v: isinstance(v, str)
    if isinstance(default, tuple) and not default:
        return "a list", lambda v: isinstance(v, (tuple, list))
    if isinstance(default, tuple) and _kind(default[0]) is not None:
        what, test = _kind(default[0])
        return f"a list of {what.removeprefix('an ').removeprefix('a ')}s", \
            lambda v: isinstance(v, (tuple, list)) and all(test(x) for x in v)
    return None


def check_types(name: str, defaults, d: dict) -> None:
    """ValueError naming ``name.key`` for a value in ``d`` of another type than the field's
    default in ``defaults`` (a dataclass instance): an integer where an integer is, True or
    False where a bool is, a list of numbers where a tuple of numbers is. Fields whose
    default is None, and the values' ranges, are their owners' checks."""
    for key, v in d.items():
        kind = _kind(getattr(defaults, key))
        if kind is not None and not kind[1](v):
            raise ValueError(f"{name}.{key}: expected {kind[0]}, got {v!r:.60}")


def _flat_sweep(choices, terrains) -> StuckSweepConfig | None:
    """The sweep of an older flat file: its candidates (none: no sweep) on its terrains."""
    if not choices:
        return None
    return StuckSweepConfig(pfs=tuple(choices), **({} if terrains is None else {"terrains": terrains}))


def get_setting(cfg: PipelineConfig, key: str):
    """The value of a `with_settings` key ("train_terrains", "search.batch_nodes") in `cfg`
    (None for a field of a part that is None: "stuck_sweep.pfs" without a sweep)."""
    value = cfg
    for name in key.split("."):
        value = None if value is None else getattr(value, name)
    return value


def with_settings(cfg: PipelineConfig, settings: dict) -> PipelineConfig:
    """`cfg` with ``settings`` changed: keys are field names ("train_terrains") or a part's
    field ("search.batch_nodes", "dagger.iterations", "stuck_sweep.pfs": a sweep with its
    other defaults when there was none); the command line's flags map onto these."""
    top = {k: v for k, v in settings.items() if "." not in k}
    nested: dict[str, dict] = {}
    for key, value in settings.items():
        if "." in key:
            part, field = key.split(".", 1)
            if part not in _PARTS:
                raise ValueError(f"PipelineConfig: no part {part!r} (parts: {', '.join(_PARTS)})")
            nested.setdefault(part, {})[field] = value
    for part, changes in nested.items():
        current = top.get(part, getattr(cfg, part))
        if current is None:  # stuck_sweep
            current = StuckSweepConfig()
        known = {f.name for f in dataclasses.fields(current)}
        if set(changes) - known:
            raise ValueError(f"PipelineConfig.{part}: unknown settings {sorted(set(changes) - known)}")
        top[part] = dataclasses.replace(current, **changes)
    return dataclasses.replace(cfg, **top)


def load_run_config(run_dir: str) -> PipelineConfig:
    """The `PipelineConfig` a pipeline run folder was made with (its config.json's "pipeline")."""
    path = os.path.join(run_dir, "config.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{run_dir!r} is not a pipeline run folder: no config.json")
    try:
        return PipelineConfig.from_dict(read_json(path, dict, ("pipeline",))["pipeline"])
    except FileError:
        raise
    except (TypeError, ValueError) as e:  # settings of another version, or edited out of range
        raise FileError(path, f"its \"pipeline\" settings do not read ({' '.join(str(e).split())[:200]})") from None
