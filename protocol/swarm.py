"""Timing and naming of the lockstep swarm, shared by hub and agents (no physics, no torch)."""

from __future__ import annotations

from dataclasses import dataclass

from skycell.protocol.config import check


@dataclass
class SwarmConfig:
    """How long each phase of the lockstep step may wait, and the key prefix (docs/ZENOH.md).

    A deadline bounds how long a frozen or dead peer can hold a step up: a late action makes
    the UAV hover (counted), late telemetry is padded as a missing neighbour (counted). The
    in-process bus never misses one: it delivers everything before it declares a deadline.
    """

    action_deadline_s: float = 1.0
    telemetry_deadline_s: float = 0.5
    join_timeout_s: float = 60.0
    lease_s: float = 1.0
    key_prefix: str = "sc"

    def validate(self) -> None:
        check(self.action_deadline_s > 0, "action_deadline_s", self.action_deadline_s, "> 0 s")
        check(
            self.telemetry_deadline_s > 0,
            "telemetry_deadline_s",
            self.telemetry_deadline_s,
            "must be > 0 (seconds)",
        )
        check(self.join_timeout_s > 0, "join_timeout_s", self.join_timeout_s, "> 0 s")
        check(self.lease_s >= 0.1, "lease_s", self.lease_s, "must be >= 0.1 (seconds)")
        check(
            self.key_prefix.isidentifier(),
            "key_prefix",
            self.key_prefix,
            "must be a short identifier such as 'sc'",
        )


def agent_seed(run_seed: int, agent_id: int) -> int:
    """The seed of agent `agent_id`'s own generators in a run seeded `run_seed`.

    Both transports and the agent processes derive it the same way, so the same run seed
    gives the same agents wherever they run. SeedSequence keeps the streams independent.
    """
    import numpy as np

    return int(np.random.SeedSequence([run_seed, agent_id, 0x5C]).generate_state(1)[0])
