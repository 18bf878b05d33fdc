"""Experiment files (`experiments/*.toml`) and their schedules, read strictly, and the cells
they make.

An experiment names a base scenario, the methods, and one or more axes; its points are the
product of the axes' values (a point of two axes is labelled `static-8`). An axis either sets
one scenario field per value (`key = "uavs.count"`) or picks a scenario per value
(`scenario = "paper-{}"`) or a reward set per value (`reward = true`, values such as "ee" and
"paper": agent/shipped.py REWARD_SETS, the reward every learner trains with). A schedule
(`experiments/schedules.toml`, refined by the file's own `[schedules.NAME]` table) says how
long to train and how many runs to evaluate.

A cell is (point, method, training seed): one training run in its own folder, evaluated on
seeded runs no training episode used; a reference policy (random, hover, spread: nothing to
train) has one cell per point, seed 0. Training seed k runs the point's scenario with seed
`seed + k`; every cell of a point is evaluated on the same runs, seeded `seed + EVAL_SEED_OFFSET
+ r` (paired across methods and training seeds), and the periodic greedy evaluations during
training on a third set, `seed + GREEDY_SEED_OFFSET + r`, so the final runs never informed
anything.
"""

from __future__ import annotations

import dataclasses
import itertools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import skycell.experiments
from skycell.agent.methods import LEARNERS
from skycell.agent.shipped import REWARD_SETS, reward_overrides
from skycell.protocol.config import ConfigError, check, from_mapping, loads_toml
from skycell.tools import scenario as sc
from skycell.tools.learn.evaluate import EVAL_SEED_OFFSET

# experiments/ is installed as the package skycell.experiments (package data), like scenarios/
EXPERIMENT_DIR = Path(skycell.experiments.__file__).resolve().parent
SCHEDULES_FILE = EXPERIMENT_DIR / "schedules.toml"
SCHEDULES = ("smoke", "cpu", "study", "paper")
# The layout of a campaign folder (experiment.json, cell.json, eval.json): a folder written by
# another schema is refused, never resumed into or overwritten. 2: eval_steps, per-run metrics
# and provenance in eval.json, reward axes.
SCHEMA = 2
# LEARNERS (agent/methods.py), then the reference policies (docs/MODEL.md, Reference
# policies): random, hover, spread run once per point, untrained, beside the learners
METHODS = ("cmad", "mad", "maddpg", "random", "hover", "spread")
REFERENCES = tuple(m for m in METHODS if m not in LEARNERS)
FIGURES = (
    "ee_normalised",
    "ee",
    "coverage",
    "energy",
    "fairness_users",
    "fairness_load",
    "bits",
    "curves",
)
GREEDY_SEED_OFFSET = 2_000_000
MethodName = Literal["cmad", "mad", "maddpg", "random", "hover", "spread"]
FigureName = Literal[
    "ee_normalised", "ee", "coverage", "energy", "fairness_users", "fairness_load", "bits", "curves"
]


@dataclass
class Axis:
    """One dimension of an experiment: a scenario field (`key`), a scenario name template
    (`scenario`, "{}" replaced by the value) or a reward set (`reward = true`) per value."""

    name: str = ""
    label: str = ""
    key: str = ""
    scenario: str = ""
    reward: bool = False
    values: list[Any] = field(default_factory=list)

    def validate(self) -> None:
        check(bool(self.name), "name", self.name, "must name the axis")
        check(
            sum((bool(self.key), bool(self.scenario), bool(self.reward))) == 1,
            "key",
            self.key,
            "give exactly one of key (a scenario field), scenario (a name template) and "
            "reward = true (reward sets)",
        )
        check(len(self.values) >= 1, "values", self.values, "must list at least one value")
        if self.reward:
            bad = [v for v in self.values if v not in REWARD_SETS]
            check(not bad, "values", bad, "reward sets are " + ", ".join(REWARD_SETS))

    def overrides(self, value: Any) -> list[str]:
        if self.key:
            return [f"{self.key}={value}"]
        return reward_overrides(str(value)) if self.reward else []
        labels = [str(v) for v in self.values]
        check(len(set(labels)) == len(labels), "values", self.values, "must be distinct")


@dataclass
class Schedule:
    """How long a schedule trains and how much it evaluates (experiments/schedules.toml)."""

    episodes: int = 1
    steps: int = 1
    eval_steps: int = 0  # steps of an evaluation run (greedy and final); 0: `steps`
    runs: int = 1
    seeds: int = 2
    greedy_every: int = 1
    greedy_runs: int = 1
    set: list[str] = field(default_factory=list)
    points: list[str] = field(default_factory=list)
    note: str = ""

    def validate(self) -> None:
        for name in ("episodes", "steps", "runs", "greedy_every", "greedy_runs"):
            check(getattr(self, name) >= 1, name, getattr(self, name), "must be >= 1")
        check(self.eval_steps >= 0, "eval_steps", self.eval_steps, "must be >= 0 (0: steps)")
        check(
            self.seeds >= 2,
            "seeds",
            self.seeds,
            "must be >= 2: an interval over training seeds needs at least two",
        )
        check(self.seeds < EVAL_SEED_OFFSET, "seeds", self.seeds, f"< {EVAL_SEED_OFFSET}")


@dataclass
class Experiment:
    """One experiment file: a base scenario, methods, axes, figures, refinements per schedule."""

    name: str = ""
    description: str = ""
    paper: str = ""
    scenario: str = "paper-gmm"
    methods: list[MethodName] = field(default_factory=lambda: list(METHODS))
    reference: str = ""
    figures: list[FigureName] = field(default_factory=list)
    axes: list[Axis] = field(default_factory=list)
    schedules: dict[str, Any] = field(default_factory=dict)
    source: str = field(default="", compare=False)

    def validate(self) -> None:
        check(bool(self.name), "name", self.name, "must name the experiment")
        check(len(self.methods) >= 1, "methods", self.methods, "must list at least one method")
        check(len(self.axes) >= 1, "axes", self.axes, "must have at least one [[axes]] table")
        bad = [s for s in self.schedules if s not in SCHEDULES]
        check(not bad, "schedules", bad, "schedules are " + ", ".join(SCHEDULES))
        labels = [p.label for p in self.points()]
        check(
            not self.reference or self.reference in labels,
            "reference",
            self.reference,
            "must be one of the points: " + ", ".join(labels),
        )

    def points(self) -> list[Point]:
        """Every point: the product of the axes' values, first axis slowest."""
        out = []
        for combo in itertools.product(*(a.values for a in self.axes)):
            scenario, overrides, coords = self.scenario, [], {}
            for axis, value in zip(self.axes, combo, strict=True):
                coords[axis.name] = value
                overrides += axis.overrides(value)
                if axis.scenario:
                    scenario = axis.scenario.replace("{}", str(value))
            label = "-".join(str(v) for v in combo)
            out.append(Point(label, scenario, overrides, coords))
        return out

    def schedule(self, name: str) -> Schedule:
        """The shared schedule `name` with this file's refinements (`set` appended)."""
        if name not in SCHEDULES:
            raise ConfigError("--schedule", name, "allowed: " + ", ".join(SCHEDULES))
        shared = tomllib.loads(SCHEDULES_FILE.read_text()).get(name, {})
        own = dict(self.schedules.get(name, {}))
        data = {**shared, **own, "set": [*shared.get("set", []), *own.get("set", [])]}
        return from_mapping(Schedule, data, prefix=f"schedules.{name}", source=self.source)


@dataclass
class Point:
    """One x-value of an experiment: its label, scenario, overrides and axis coordinates."""

    label: str
    scenario: str
    overrides: list[str]
    coords: dict[str, Any]


@dataclass
class Cell:
    """(point, method, training seed) of one experiment at one schedule: the recipe, enough to
    rebuild its scenario in any process and to tell it from another cell in the same folder."""

    experiment: str
    schedule: str
    point: str
    coords: dict[str, Any]
    method: str
    seed: int
    scenario: str
    overrides: list[str]
    csv: str | None
    episodes: int
    steps: int
    runs: int
    greedy_every: int
    greedy_runs: int
    eval_steps: int = 0

    @property
    def run_steps(self) -> int:
        """Steps of one evaluation run (greedy and final)."""
        return self.eval_steps or self.steps

    @property
    def folder(self) -> Path:
        """Relative to the output folder."""
        return Path("cells") / self.point / self.method / f"seed-{self.seed}"

    @property
    def learner(self) -> bool:
        return self.method in LEARNERS

    def recipe(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def load(self, steps: int | None = None) -> sc.Scenario:
        """The training scenario, or with `steps` the same world run for that many steps (an
        evaluation run)."""
        base = sc.load(self.scenario)
        extra = [
            f"method={self.method}",
            f"episodes={self.episodes}",
            f"steps={self.steps if steps is None else steps}",
            f"seed={base.seed + self.seed}",
        ]
        return sc.load(self.scenario, [*self.overrides, *extra], csv=self.csv)

    def load_eval(self) -> sc.Scenario:
        return self.load(steps=self.run_steps)

    def eval_seed(self, scenario: sc.Scenario) -> int:
        return scenario.seed - self.seed + EVAL_SEED_OFFSET

    def greedy_seed(self, scenario: sc.Scenario) -> int:
        return scenario.seed - self.seed + GREEDY_SEED_OFFSET

    def cost(self) -> float:
        """Estimated CPU milliseconds, to order the cells (longest first) and weigh the ETA:
        training per step as measured for the cpu schedule (experiments/schedules.toml:
        DDQN 0.43 ms per UAV; MADDPG 37 ms at 8 UAVs per agent, about half that grouped,
        agent/maddpg_group.py, growing as U^1.7), about 0.5 s per
        episode for checkpoints, replay saves, curve plots and greedy evaluations, and the
        evaluation at about 60 us per run-step at 8 UAVs."""
        u = float(_count(self))
        train = 0.0
        if self.learner:
            per = 0.43 * u if self.method != "maddpg" else 19.0 * (u / 8.0) ** 1.7
            train = self.episodes * (self.steps * per + 500.0)
        greedy = self.greedy_runs * (self.episodes // self.greedy_every + 1) if self.learner else 0
        return train + 0.0075 * u * self.run_steps * (self.runs + greedy) + 300.0


def _count(cell: Cell) -> int:
    for o in cell.overrides:
        if o.startswith("uavs.count="):
            return int(o.split("=", 1)[1])
    return 8


def available() -> list[str]:
    """Names of the experiments shipped in experiments/."""
    return sorted(p.stem for p in EXPERIMENT_DIR.glob("*.toml") if p != SCHEDULES_FILE)


def load_experiment(name_or_path: str) -> Experiment:
    """A shipped experiment by name, or a TOML file by path; unknown keys are errors."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        path = EXPERIMENT_DIR / f"{name_or_path}.toml"
        if not path.is_file() or path == SCHEDULES_FILE:
            raise ConfigError(
                "experiment", name_or_path, "unknown; shipped: " + ", ".join(available())
            )
    elif not path.is_file():
        raise ConfigError("experiment", name_or_path, "no such file")
    try:
        data = loads_toml(path.read_text(), "<file>", str(path))  # nesting bounded
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError("<file>", str(path), f"is not valid TOML: {exc}") from None
    exp = from_mapping(Experiment, data, source=str(path))
    exp.source = str(path)
    return exp


def cells(
    exp: Experiment,
    schedule_name: str,
    methods: list[str] | None = None,
    csv: str | None = None,
) -> list[Cell]:
    """Every cell of the experiment at this schedule (the schedule's point subset; `methods` a
    subset of the file's), each scenario loaded once here so a bad override fails before
    anything runs."""
    sched = exp.schedule(schedule_name)
    chosen = list(exp.methods)
    if methods is not None:
        bad = [m for m in methods if m not in METHODS]
        if bad:
            raise ConfigError("--methods", ",".join(bad), "allowed: " + ", ".join(METHODS))
        absent = [m for m in methods if m not in exp.methods]
        if absent:
            raise ConfigError(
                "--methods",
                ",".join(absent),
                f"experiment {exp.name} has only: " + ", ".join(exp.methods),
            )
        chosen = [m for m in exp.methods if m in methods]
    points = exp.points()
    labels = [p.label for p in points]
    unknown = [p for p in sched.points if p not in labels]
    if unknown:
        raise ConfigError(
            f"schedules.{schedule_name}.points", unknown, "points are " + ", ".join(labels)
        )
    if sched.points:
        points = [p for p in points if p.label in sched.points]
    out = []
    for point in points:
        for method in chosen:
            for seed in range(sched.seeds if method in LEARNERS else 1):
                cell = Cell(
                    experiment=exp.name,
                    schedule=schedule_name,
                    point=point.label,
                    coords=point.coords,
                    method=method,
                    seed=seed,
                    scenario=point.scenario,
                    overrides=[*sched.set, *point.overrides],
                    csv=str(Path(csv).resolve()) if csv else None,
                    episodes=sched.episodes,
                    steps=sched.steps,
                    runs=sched.runs,
                    greedy_every=sched.greedy_every,
                    greedy_runs=sched.greedy_runs,
                    eval_steps=sched.eval_steps,
                )
                if seed == 0:
                    _check_csv(cell.load())
                out.append(cell)
    return out


def _check_csv(scenario: sc.Scenario) -> None:
    for g in scenario.world.users:
        path = getattr(g, "csv_path", "")
        if getattr(g, "placement", "") == "csv" and not Path(path).is_file():
            raise ConfigError(
                "--csv",
                path,
                "no such file: this experiment needs the user positions CSV "
                "(README, the Drumcondra positions)",
            )
