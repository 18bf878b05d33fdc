"""What a valid message's values can be in one run: the plausibility fence behind the codec.

The codec (`codec.py`) checks each field against what the protocol allows anywhere: finite
floats, non-negative energies, known ids. A telemetry message that says a UAV is at 1e30 m or
has spent 3e38 J passes that, yet no world of this run could have sent it. `Bounds` holds the
run's own limits (the area and altitude band, the battery, the largest energy one step can
cost, the episode length and count, the user count) and refuses a Telemetry, Observation or
Action outside them with a `ProtocolError` of reason "implausible" that names the field, the
value and the allowed range, so a receiver counts it in its `RejectLog` like any other refusal.

Where the numbers come from: the hub derives them from its world (`hub/bounds.py`) and sends
them in the Welcome's scenario mapping under "bounds"; an agent never looks at the world, it
reads them from there (`Bounds.from_welcome`). Values arrive as float32 on the wire (codec.py),
so every comparison allows the float32 rounding of the bound (`_slack`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .config import from_mapping
from .errors import ProtocolError
from .messages import Action, Observation, Telemetry

__all__ = ["Bounds"]

WELCOME_KEY = "bounds"


def _slack(x: float) -> float:
    """Float32 keeps ~7 digits: a value at the bound may come back a few ulps past it."""
    return 1e-3 + 1e-6 * abs(x)


@dataclass(frozen=True)
class Bounds:
    """The run's limits on message values (module docstring). `step_energy_max`: the most
    energy (J) one step can cost a UAV; `reach`: the longest displacement the world executes
    in a step (m); `steps`: the last step of an episode; `episodes`: how many there are."""

    width: float
    height: float
    h_min: float
    h_max: float
    battery_j: float
    step_energy_max: float
    reach: float
    steps: int
    episodes: int
    n_users: int

    def __post_init__(self) -> None:
        # the limits with their slack, once: a valid message passes in one chained comparison
        # per field and only a suspect one goes through the checks that name the field
        lim = {}
        for name, lo, hi in (
            ("x", 0.0, self.width), ("y", 0.0, self.height), ("h", self.h_min, self.h_max),
            ("e", 0.0, self.step_energy_max), ("left", 0.0, self.battery_j),
            ("used", 0.0, self.battery_j + self.step_energy_max),
        ):  # fmt: skip
            lim[name] = (lo - _slack(lo), hi + _slack(hi))
        object.__setattr__(self, "_lim", lim)

    def _fast(self, pos: tuple[float, float, float], energy: float) -> bool:
        lim = self._lim  # type: ignore[attr-defined]
        x0, x1 = lim["x"]
        y0, y1 = lim["y"]
        h0, h1 = lim["h"]
        e0, e1 = lim["e"]
        x, y, h = pos
        return x0 <= x <= x1 and y0 <= y <= y1 and h0 <= h <= h1 and e0 <= energy <= e1

    @classmethod
    def from_welcome(cls, scenario: dict[str, Any]) -> Bounds | None:
        """The bounds a hub welcomed with, or None from an older hub that sent none."""
        data = scenario.get(WELCOME_KEY)
        if data is None:
            return None
        return from_mapping(cls, data, WELCOME_KEY, "Welcome")

    def to_dict(self) -> dict[str, Any]:  # the fields, not the cache
        return {f: getattr(self, f) for f in self.__dataclass_fields__}

    # ---- checks ---------------------------------------------------------------------------
    def _range(self, kind: str, field: str, v: float, lo: float, hi: float) -> None:
        if not (lo - _slack(lo) <= v <= hi + _slack(hi)):
            raise ProtocolError(
                kind,
                field,
                f"got {v!r}; this run allows [{lo:g}, {hi:g}]",
                reason="implausible",
                value=v,
            )

    def _step(self, kind: str, episode: int, step: int) -> None:
        if episode >= self.episodes:
            raise ProtocolError(
                kind, "episode", f"got {episode}; this run has episodes 0..{self.episodes - 1}",
                reason="implausible", value=episode,
            )  # fmt: skip
        if step > self.steps:
            raise ProtocolError(
                kind, "step", f"got {step}; an episode of this run has steps 0..{self.steps}",
                reason="implausible", value=step,
            )  # fmt: skip

    def _pos(self, kind: str, pos: tuple[float, float, float]) -> None:
        x, y, h = pos
        self._range(kind, "pos[0]", x, 0.0, self.width)
        self._range(kind, "pos[1]", y, 0.0, self.height)
        self._range(kind, "pos[2]", h, self.h_min, self.h_max)

    def check_telemetry(self, t: Telemetry) -> None:
        """Raises ProtocolError("Telemetry", field, ..., reason="implausible") if `t` could not
        come from a UAV of this run."""
        if (
            self._fast(t.pos, t.energy)
            and t.episode < self.episodes
            and t.step <= self.steps
            and t.score <= self.n_users
            and t.score_free <= self.n_users
        ):
            return
        self._step("Telemetry", t.episode, t.step)
        self._pos("Telemetry", t.pos)
        self._range("Telemetry", "energy", t.energy, 0.0, self.step_energy_max)
        self._range("Telemetry", "score", t.score, 0, self.n_users)
        self._range("Telemetry", "score_free", t.score_free, 0, self.n_users)

    def check_observation(self, o: Observation) -> None:
        """As `check_telemetry`, for the hub's observation of one UAV."""
        lim = self._lim  # type: ignore[attr-defined]
        if (
            self._fast(o.pos, o.energy)
            and lim["left"][0] <= o.energy_left <= lim["left"][1]
            and lim["used"][0] <= o.energy_used <= lim["used"][1]
            and o.episode < self.episodes
            and o.step <= self.steps
            and o.n_users == self.n_users
        ):
            return
        self._step("Observation", o.episode, o.step)
        self._pos("Observation", o.pos)
        self._range("Observation", "energy", o.energy, 0.0, self.step_energy_max)
        self._range("Observation", "energy_left", o.energy_left, 0.0, self.battery_j)
        # spending stops once the battery is empty: at most one step past it
        hi = self.battery_j + self.step_energy_max
        self._range("Observation", "energy_used", o.energy_used, 0.0, hi)
        if o.n_users != self.n_users:
            raise ProtocolError(
                "Observation", "n_users", f"got {o.n_users}; this run has {self.n_users} users",
                reason="implausible", value=o.n_users,
            )  # fmt: skip

    def check_action(self, a: Action) -> None:
        """A continuous move longer than twice the world's reach is no policy's step: refused
        (a move just past the reach is the world's to refuse: it hovers, docs/MODEL.md)."""
        self._step("Action", a.episode, a.step)
        if a.move is not None:
            norm = (a.move[0] ** 2 + a.move[1] ** 2 + a.move[2] ** 2) ** 0.5
            self._range("Action", "move", norm, 0.0, 2.0 * self.reach)
