"""Scenario files: one TOML file holds a whole experiment (world, learners, swarm timing).

A scenario is named (`paper-gmm`, looked up in the repository's `scenarios/` folder) or a path.
`--set section.field=value` overrides any field; the world's sections may be named without
their `world.` prefix (`--set uavs.count=12`), the learners' without `agent.`
(`--set ddqn.lr=3e-4`). Unknown keys and ill-typed values are errors naming the field, the
value and what is allowed (protocol/config.py).

The agent's state normalisers (area, altitude band, range, e_ref) and the learners' schedule
and MADDPG's flight limits are derived here from the world and the episode count
(`DERIVED`): agent/ knows no physics, so the numbers reach it as configuration. One goes the
other way: the hub knows no learning, so MADDPG's coverage range reaches it as the world's
`channel.free_range_m` (0 unless the method is maddpg with reward "coverage-range"). Those fields
have one source, so a file or `--set` that sets one is refused, naming what sets it, rather
than silently overwritten. `Scenario.to_dict()` leaves them out and every load derives them
again: an agent process, a checkpoint or `hub --scenario-json` rebuilds them from the world it
is given. A mapping written before to_dict left them out (older checkpoints) still loads when
the values it carries are the ones derived from it; a value that differs is refused.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import skycell.scenarios
from skycell.agent.config import AgentConfig, MADDPGConfig
from skycell.hub.config import WorldConfig
from skycell.protocol.config import (
    ConfigError,
    apply_override,
    check,
    from_mapping,
    loads_toml,
    parse_override,
    to_mapping,
)
from skycell.protocol.swarm import SwarmConfig

# scenarios/ is installed as the package skycell.scenarios (package data), so a name
# resolves the same in a clone and in an installed copy such as the Docker image
# Episodes of a run at most (the paper trains 250).
MAX_EPISODES = 100_000
SCENARIO_DIR = Path(skycell.scenarios.__file__).resolve().parent
Method = Literal["cmad", "mad", "maddpg", "random", "hover", "spread"]
_WORLD_KEYS = {f.name for f in dataclasses.fields(WorldConfig)}
_AGENT_KEYS = {f.name for f in dataclasses.fields(AgentConfig)}

# Fields of the agent config that `derive` computes, and what a user sets instead.
_E_REF = "world.dt, world.energy, world.uavs.xy_step and world.uavs.z_step"
DERIVED: dict[str, str] = {
    "agent.state.width": "world.area.width",
    "agent.state.height": "world.area.height",
    "agent.state.h_min": "world.area.h_min",
    "agent.state.h_max": "world.area.h_max",
    "agent.state.range_m": "world.comms.range_m",
    "agent.state.max_neighbours": "world.comms.max_neighbours",
    "agent.state.e_ref": _E_REF,
    "agent.state.e_hover": "world.dt and world.energy",
    "agent.ddqn.episodes": "episodes",
    "agent.maddpg.episodes": "episodes",
    "agent.maddpg.altitude": "world.uavs.initial_altitude",
    "agent.maddpg.max_distance": "world.uavs.xy_step",
    "agent.state.z_step": "world.uavs.z_step",
    "agent.spread.flight_altitude": "agent.spread.altitude (unset: world.uavs.initial_altitude)",
    # the other way round: a world field that follows from the learner (MADDPG's coverage
    # range is the hub's free range; the hub knows no learning, so it is told)
    "world.channel.free_range_m": (
        "agent.maddpg.reward and agent.maddpg.coverage_range_m (with method 'maddpg'; "
        "0 for every other method)"
    ),
}


@dataclass
class Scenario:
    """An experiment: what world, which method, how long, how the swarm keeps time."""

    name: str = "custom"
    description: str = ""
    seed: int = 0
    method: Method = "cmad"
    episodes: int = 250
    world: WorldConfig = field(default_factory=WorldConfig)
    agent: AgentConfig = field(default_factory=AgentConfig)
    swarm: SwarmConfig = field(default_factory=SwarmConfig)
    source: str = field(default="", compare=False)

    def validate(self) -> None:
        # the seed travels in every Welcome as a msgpack uint64
        check(0 <= self.seed < 2**64, "seed", self.seed, "must be an int in 0..2**64-1")
        check(
            1 <= self.episodes <= MAX_EPISODES,
            "episodes",
            self.episodes,
            f"must be 1..{MAX_EPISODES}",
        )

    def to_dict(self) -> dict[str, Any]:
        """The scenario as a plain mapping that `load(data=...)` reads back to an equal
        Scenario; the derived fields are left out (the loader derives them again)."""
        data = to_mapping(self)
        data.pop("source", None)
        for dotted in DERIVED:
            _pop(data, dotted.split("."))
        return data


def available() -> list[str]:
    """Names of the scenarios shipped in scenarios/."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def resolve_path(name_or_path: str) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ConfigError("--scenario", name_or_path, "no such file")
        return path
    candidate = SCENARIO_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        raise ConfigError("--scenario", name_or_path, "unknown; shipped: " + ", ".join(available()))
    return candidate


def _qualify(path: list[str]) -> list[str]:
    if path[0] in _WORLD_KEYS:
        return ["world", *path]
    if path[0] in _AGENT_KEYS:
        return ["agent", *path]
    return path


def load(
    name_or_path: str | None = None,
    overrides: Iterable[str] = (),
    csv: str | None = None,
    data: dict[str, Any] | None = None,
) -> Scenario:
    """Read a scenario (name, path or an already-parsed mapping), apply `--set` overrides and
    `--csv PATH` (the path of every csv user group), derive the agents' normalisers."""
    source = "<defaults>"
    base_dir = Path.cwd()
    if data is None:
        data = {}
        if name_or_path is not None:
            path = resolve_path(name_or_path)
            source = str(path)
            base_dir = path.parent
            try:
                data = loads_toml(path.read_text(encoding="utf-8"), "--scenario", source)
            except tomllib.TOMLDecodeError as exc:
                raise ConfigError("<file>", source, f"is not valid TOML: {exc}") from None
            except UnicodeDecodeError as exc:
                raise ConfigError(
                    "--scenario", source, f"is not a TOML text file (UTF-8): byte "
                    f"0x{exc.object[exc.start]:02x} at offset {exc.start}",
                ) from None  # fmt: skip
        _refuse_derived(data, source)
    else:
        data = _deep_copy(data)
        _check_carried_derived(data, "<mapping>")
    for text in overrides:
        keys, value = parse_override(text)
        keys = _qualify(keys)
        _refuse_derived(_nest(keys, value), "--set")
        apply_override(data, keys, value)
    if csv is not None:
        groups = data.setdefault("world", {}).get("users", [])
        hits = [g for g in groups if g.get("placement") == "csv"]
        if not hits:
            raise ConfigError("--csv", csv, "the scenario has no user group with placement 'csv'")
        for g in hits:
            g["csv_path"] = str(Path(csv).resolve())
    for g in data.get("world", {}).get("users", []) or []:
        if isinstance(g, dict) and g.get("csv_path"):
            p = Path(g["csv_path"])
            g["csv_path"] = str(p if p.is_absolute() else (base_dir / p).resolve())
    scenario = from_mapping(Scenario, data, source=source)
    scenario.source = source
    derive(scenario)
    return scenario


def derive(scenario: Scenario) -> None:
    """Fill the fields of the agent config that follow from the world and the episode count
    (`DERIVED`; the state's normalisers: docs/MODEL.md, State and reward)."""
    import numpy as np

    from skycell.agent.reference import check_spread
    from skycell.hub.energy import StepEnergy

    w = scenario.world
    st = scenario.agent.state
    st.width, st.height = w.area.width, w.area.height
    st.h_min, st.h_max = w.area.h_min, w.area.h_max
    st.range_m = w.comms.range_m
    st.max_neighbours = w.comms.max_neighbours
    # e_ref: the largest energy one of the 7 moves can cost in a step (docs/MODEL.md, State
    # and reward; with zeng2019 a 10 m climb, dt P(0) + m g zs = 1738.1 J)
    xs, zs = w.uavs.xy_step, w.uavs.z_step
    moves = [(xs, 0, 0), (0, xs, 0), (0, 0, zs), (0, 0, -zs), (0, 0, 0)]
    energy = StepEnergy(w.dt, w.energy)
    st.e_ref = energy.largest(np.array(moves, dtype=np.float64))
    st.e_hover = float(energy.of(np.zeros(3))[()])  # dt P(0): the EE reward's unit
    scenario.agent.ddqn.episodes = scenario.episodes
    scenario.agent.maddpg.episodes = scenario.episodes
    scenario.agent.maddpg.altitude = w.uavs.initial_altitude
    scenario.agent.maddpg.max_distance = w.uavs.xy_step
    st.z_step = w.uavs.z_step
    sp = scenario.agent.spread  # settable, with the start altitude as its default
    sp.flight_altitude = w.uavs.initial_altitude if sp.altitude is None else sp.altitude
    # the cells' spacing matters only where the placement is flown
    check_spread(sp, w.uavs.count, st, w.uavs.d_col if scenario.method == "spread" else 0.0)
    # only MADDPG's reward reads the hub's interference-free figures (docs/MODEL.md, MADDPG)
    maddpg = scenario.method == "maddpg"
    w.channel.free_range_m = scenario.agent.maddpg.free_range_m if maddpg else 0.0


# Keys older versions wrote into every scenario mapping (and so into checkpoints) that no
# longer exist; they never did anything, so a mapping that carries one still loads. A file
# that sets one is refused as an unknown key like any other.
_RETIRED = ("swarm.transport",)
# the agent.maddpg fields every mapping held before the reward choice (to_dict's, whole)
_OLD_MADDPG = {f.name for f in dataclasses.fields(MADDPGConfig)} - {
    "reward", "coverage_range_m", "episodes", "altitude", "max_distance",
}  # fmt: skip


def _lookup(data: Any, path: list[str]) -> tuple[bool, Any]:
    node = data
    for part in path:
        if not isinstance(node, dict) or part not in node:
            return False, None
        node = node[part]
    return True, node


def _pop(data: Any, path: list[str]) -> None:
    found, parent = _lookup(data, path[:-1])
    if found and isinstance(parent, dict):
        parent.pop(path[-1], None)


def _nest(path: list[str], value: Any) -> dict[str, Any]:
    """`--set a.b.c=v` as the mapping {"a": {"b": {"c": v}}} a file would hold."""
    for part in reversed(path):
        value = {part: value}
    return value


def _derived_error(dotted: str, value: Any, source: str, extra: str = "") -> ConfigError:
    origin = DERIVED[dotted]
    those = "those" if " and " in origin else "that"
    return ConfigError(
        dotted, value, f"is derived from {origin}{extra}; set {those} instead", source
    )


def _refuse_derived(data: dict[str, Any], source: str) -> None:
    """A file or `--set` may not set a derived field: derive() would overwrite it."""
    for dotted in DERIVED:
        found, value = _lookup(data, dotted.split("."))
        if found:
            raise _derived_error(dotted, value, source)


def _check_carried_derived(data: dict[str, Any], source: str) -> None:
    """Accept and drop the derived values a mapping carries (one written before to_dict left
    them out) when they are what derive() makes of that mapping; refuse one that differs,
    since the mapping's world and its agent config then disagree."""
    for dotted in _RETIRED:
        _pop(data, dotted.split("."))
    # a mapping written whole (every other maddpg field there) before agent.maddpg.reward
    # existed was trained with the reward of that time, which is called this today
    found, maddpg = _lookup(data, ["agent", "maddpg"])
    if found and isinstance(maddpg, dict) and "reward" not in maddpg and _OLD_MADDPG <= set(maddpg):
        maddpg["reward"] = "interference-free"
    carried = {}
    for dotted in DERIVED:
        found, value = _lookup(data, dotted.split("."))
        if found:
            carried[dotted] = value
            _pop(data, dotted.split("."))
    if not carried:
        return
    scenario = from_mapping(Scenario, data, source=source)
    derive(scenario)
    for dotted, value in carried.items():
        whole = {"agent": to_mapping(scenario.agent), "world": to_mapping(scenario.world)}
        _, expected = _lookup(whole, dotted.split("."))
        if value != expected:
            raise _derived_error(dotted, value, source, f" (which gives {expected!r} here)")


def _deep_copy(data: Any) -> Any:
    if isinstance(data, dict):
        return {k: _deep_copy(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_deep_copy(v) for v in data]
    return data


def check_checkpoint_model(checkpoint: Any, scenario: Scenario, allow: bool = False) -> None:
    """Refuse a checkpoint trained on another world model than `scenario`'s (a
    CheckpointError naming each difference), or, when `allow`, say so on stderr and go on."""
    import sys

    diffs = checkpoint.check_world_model(scenario.world.model_fingerprint(), allow)
    if diffs:
        print(
            f"warning: {checkpoint.directory} was trained on another world model ("
            + "; ".join(diffs)
            + "); running it anyway (--allow-model-mismatch)",
            file=sys.stderr,
        )
