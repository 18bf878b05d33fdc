"""Which telemetry each method's agents exchange: the part of a method the protocol sees.

The hub needs it to pick the observation's neighbour view ("global" for MADDPG, "anr" for the
rest) and to set the paper's overhead bound beside the measured figures, and it must not
import agent/ (the learners) to find out; the agents' policies take their `sends` from here
(agent/methods.py), so the two sides cannot disagree.

    "neighbours"  telemetry to the at most K neighbours in range (CMAD-DDQN)
    "all"         telemetry to every other agent (MADDPG's global state)
    "none"        no telemetry (MAD-DDQN, random, hover, spread)
"""

from __future__ import annotations

SENDS: dict[str, str] = {
    "cmad": "neighbours",
    "mad": "none",
    "maddpg": "all",
    "random": "none",
    "hover": "none",
    "spread": "none",
}
# The paper's names, accepted wherever a method is named.
ALIASES: dict[str, str] = {"cmad-ddqn": "cmad", "mad-ddqn": "mad"}


def canonical(method: str) -> str:
    """The method's own name (an alias resolved; anything else unchanged)."""
    return ALIASES.get(method, method)


def sends(method: str) -> str:
    """Whom agents running `method` send telemetry to: "neighbours", "all" or "none"."""
    name = canonical(method)
    if name not in SENDS:
        allowed = ", ".join([*SENDS, *ALIASES])
        raise ValueError(f"unknown method {method!r}; allowed: {allowed}")
    return SENDS[name]
