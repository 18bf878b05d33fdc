"""The trained agents the project ships, and which run they fit.

`checkpoints/<scenario>/<reward>/<method>/` (installed as the package `skycell.checkpoints`, so
an installed copy and the Docker image carry them as a clone does) holds one checkpoint folder
per reward set and trained method. A reward set (`REWARD_SETS`) names the reward every learner
of the swarm learnt with: `ee`, the rewards aligned with energy efficiency, and `paper`, the
paper's own (Eq. 9-10, and MADDPG's interference-free one). Each folder holds the agents'
files as `skycell train` saved them (agent/checkpoint.py, with its manifest of checksums) and
`shipped.json`, which says how they were made: the reward, the exact `skycell train` and
`skycell ship` commands and their commits, the scenario and world-model fingerprint, the
episodes, and the final evaluation with its 95 % CI beside the random, hover and spread
policies' on the same seeded runs (`skycell ship` writes it, tools/learn/ship.py).

A run "fits" a shipped checkpoint when it flies the same method with the same reward and the
same number of UAVs in the same world: the world model fingerprint and the world section of
the scenario are equal, apart from the episode length and the seeds, which a trained policy
does not depend on, and the networks have the same shape (the learners' other settings only
shape training). A run that does not fit is told why (the first differences, by dotted name),
so `skycell up` can say that it flies untrained networks and what would make the shipped ones
fit.

`agent/` reads only the folder and plain dicts here; the scenario arrives as the mapping the
hub's Welcome carries (or `Scenario.to_dict()` in-process), never as the hub's objects.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from skycell.agent.config import REWARD_FIELD
from skycell.agent.config import reward_of as config_reward_of

SHIPPED_INFO = "shipped.json"
SHIPPED_FORMAT = "skycell-shipped-agents"
# world fields a trained policy does not depend on: how long an episode runs
IGNORED_WORLD_FIELDS = ("steps",)
# the learners' fields that shape the networks that fly (the rest only shape training)
NETWORK_FIELDS = (("agent", "ddqn", "hidden"), ("agent", "maddpg", "actor_hidden"))


@dataclass(frozen=True)
class Shipped:
    """One shipped checkpoint folder and its `shipped.json`."""

    path: Path
    info: dict[str, Any]

    @property
    def method(self) -> str:
        return str(self.info["method"])

    @property
    def scenario_name(self) -> str:
        return str(self.info["scenario"].get("name", ""))

    @property
    def n_agents(self) -> int:
        return int(self.info["scenario"]["world"]["uavs"]["count"])

    @property
    def reward(self) -> str:
        """The reward the agents learnt with, by its name in the agent config."""
        return reward_of(self.method, self.info["scenario"])

    @property
    def reward_set(self) -> str:
        """The set it belongs to (`ee`, `paper`): its folder's parent."""
        return self.path.parent.name

    @property
    def label(self) -> str:
        """`checkpoints/paper-gmm/ee/cmad`, as a user finds it in a clone."""
        return f"checkpoints/{self.path.parent.parent.name}/{self.reward_set}/{self.path.name}"

    def describe(self) -> str:
        """One line for a terminal: what flies and how it was made."""
        ev = self.info.get("evaluation", {})
        ee = ev.get("energy_efficiency_bits_per_joule")
        made = f"reward {self.reward!r}, {self.info.get('episodes', '?')} episodes"
        if ee:
            made += f"; EE {ee['mean']:,.0f} ± {ee['ci95']:,.0f} bit/J over {ev.get('runs')} runs"
        return f"the shipped {self.method} agents ({self.label}: {made})"


def root() -> Path:
    """The folder of shipped checkpoints (the package `skycell.checkpoints`)."""
    from skycell import checkpoints

    return Path(checkpoints.__file__).resolve().parent


def available(base: Path | None = None) -> list[Shipped]:
    """Every shipped checkpoint folder with a readable `shipped.json`."""
    base = base or root()
    out = []
    for info_path in sorted(base.glob(f"*/*/*/{SHIPPED_INFO}")):
        info = json.loads(info_path.read_text())
        if info.get("format") == SHIPPED_FORMAT:
            out.append(Shipped(info_path.parent, info))
    return out


# Each set: the reward of every learner, by method (the values agent.reward and
# agent.maddpg.reward take), so one name picks the whole swarm's
REWARD_SETS: dict[str, dict[str, str]] = {
    "ee": {"cmad": "ee", "mad": "ee", "maddpg": "coverage-range"},
    "paper": {"cmad": "paper", "mad": "paper", "maddpg": "interference-free"},
}


def reward_of(method: str, scenario: dict[str, Any]) -> str:
    """`method`'s reward in a scenario mapping (agent/config.py reward_of)."""
    return config_reward_of(method, scenario.get("agent", {}))


def with_reward(method: str, scenario: dict[str, Any], reward: str | None) -> dict[str, Any]:
    """A copy of the scenario mapping whose `method` learns with `reward` (None: unchanged)."""
    field, _ = REWARD_FIELD.get(method, (None, ""))
    if field is None or reward is None:
        return scenario
    out = json.loads(json.dumps(scenario))
    node = out.setdefault("agent", {})
    for part in field[:-1]:
        node = node.setdefault(part, {})
    node[field[-1]] = reward
    return out


def reward_overrides(name: str) -> list[str]:
    """The `--set` overrides that make a swarm learn with reward set `name`."""
    if name not in REWARD_SETS:
        allowed = ", ".join(REWARD_SETS)
        raise ValueError(f"--reward {name!r}: unknown reward set; allowed: {allowed}")
    rewards = REWARD_SETS[name]
    return [f"agent.reward={rewards['cmad']}", f"agent.maddpg.reward={rewards['maddpg']}"]


def set_of(method: str, reward: str) -> str:
    """The reward set `method` learning with `reward` belongs to."""
    for name, rewards in REWARD_SETS.items():
        if rewards.get(method) == reward:
            return name
    raise ValueError(f"{method} with reward {reward!r} belongs to no reward set ({REWARD_SETS})")


def _world(scenario: dict[str, Any]) -> dict[str, Any]:
    world = dict(scenario.get("world", {}) or {})
    for key in IGNORED_WORLD_FIELDS:
        world.pop(key, None)
    return world


def _diff(have: Any, want: Any, name: str) -> list[str]:
    if isinstance(have, dict) and isinstance(want, dict):
        out = []
        for key in sorted(set(have) | set(want)):
            out += _diff(have.get(key), want.get(key), f"{name}.{key}" if name else key)
        return out
    return [] if have == want else [f"{name}: shipped {have!r}, this run {want!r}"]


def mismatch(
    shipped: Shipped, method: str, scenario: dict[str, Any], world_model: dict[str, Any]
) -> list[str]:
    """Why a run does not fit `shipped` (empty: it fits)."""
    out = []
    if shipped.method != method:
        out.append(f"method: shipped {shipped.method!r}, this run {method!r}")
    elif shipped.reward != reward_of(method, scenario):
        name = "agent." + ".".join(REWARD_FIELD[method][0])
        out.append(f"{name}: shipped {shipped.reward!r}, this run {reward_of(method, scenario)!r}")
    out += _diff(shipped.info.get("world_model", {}), world_model, "world_model")
    out += _diff(_world(shipped.info["scenario"]), _world(scenario), "world")
    for path in NETWORK_FIELDS:
        have, want = _get(shipped.info["scenario"], path), _get(scenario, path)
        if want is not None and list(have or []) != list(want):
            out.append(f"{'.'.join(path)}: shipped {have!r}, this run {want!r}")
    return out


def _get(d: Any, path: tuple[str, ...]) -> Any:
    for key in path:
        d = d.get(key) if isinstance(d, dict) else None
    return d


def find(
    method: str,
    scenario: dict[str, Any],
    world_model: dict[str, Any],
    base: Path | None = None,
) -> tuple[Shipped | None, str]:
    """The shipped checkpoint this run fits, or None and the reason in one line (the closest
    candidate's first differences: same method first, then the fewest differences)."""
    ships = available(base)
    same = [s for s in ships if s.method == method]
    if not same:
        have = ", ".join(sorted({s.method for s in ships})) or "none"
        return None, f"no shipped {method} agents (shipped methods: {have})"
    scored = sorted(((mismatch(s, method, scenario, world_model), s) for s in same),
                    key=lambda t: len(t[0]))  # fmt: skip
    diffs, best = scored[0]
    if not diffs:
        return best, ""
    shown = "; ".join(diffs[:3]) + (f"; and {len(diffs) - 3} more" if len(diffs) > 3 else "")
    return None, f"the shipped {method} agents ({best.label}) do not fit: {shown}"
