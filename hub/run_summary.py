"""Run summaries, the hub's side of them: `run_figures`, what every hub's summary holds on
either transport (the in-process swarm's, tools/swarm/up.py, and the Zenoh hub's), and
`run_summary`, the Zenoh hub's with what only a hub over a network knows: membership, refused
and impostor messages, reports lost, per-episode wall time, timing, the security bytes apart.

Kept apart from hub/process.py, which runs the steps; `run_summary` only reads what the
HubProcess gathered, so a summary so far (a stopped run) and a whole one are built the same
way. The hub builds its own summary: nothing of tools/ is handed to it.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from skycell.protocol.accounting import Ledger, paper_bound_bits
from skycell.protocol.reports import rejections_by_cause
from skycell.protocol.security import security_bytes

METRIC_KEYS = (
    "energy_efficiency_bits_per_joule",
    "coverage_pct",
    "total_energy_j",
    "fairness_users",
    "fairness_load",
    "deaths",
)


def combine_episodes(episodes: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Whole-run figures from per-episode ones: EE is total bits over total energy (Eq. 8
    over the run), energy and deaths add up, the rest average over episodes."""
    if not episodes:
        return {k: 0.0 for k in METRIC_KEYS}
    bits = sum(e["total_bits"] for e in episodes)
    energy = sum(e["total_energy_j"] for e in episodes)
    return {
        "energy_efficiency_bits_per_joule": bits / energy if energy > 0 else 0.0,
        "coverage_pct": float(np.mean([e["coverage_pct"] for e in episodes])),
        "total_energy_j": energy,
        "total_bits": bits,
        "fairness_users": float(np.mean([e["fairness_users"] for e in episodes])),
        "fairness_load": float(np.mean([e["fairness_load"] for e in episodes])),
        "deaths": float(sum(e["deaths"] for e in episodes)),
    }


def overhead_figures(
    ledger: Ledger, n_agents: int, steps: int, sends: str, max_neighbours: int
) -> dict[str, Any]:
    """Overhead totals, per UAV per step, and the paper's bound beside them: U_L is the UAV
    and its at most K neighbours, U_G the whole fleet. `steps` counts exchanges: every
    observation, the episode's step 0 and its last one included."""
    tot = ledger.totals()
    per_uav_step = tot["payload_bits"] / (n_agents * steps) if steps and n_agents else 0.0
    wire_per_uav_step = tot["wire_bits"] / (n_agents * steps) if steps and n_agents else 0.0
    messages = tot["messages"]
    e_bits = tot["payload_bits"] / messages if messages else 0.0
    if sends == "all":
        peers = n_agents
    elif sends == "neighbours":
        peers = min(max_neighbours, n_agents - 1) + 1
    else:
        peers = 1
    return {
        "overhead_payload_bits": tot["payload_bits"],
        "overhead_wire_bits": tot["wire_bits"],
        "overhead_messages": messages,
        "overhead_bits_per_uav_step": per_uav_step,
        "overhead_wire_bits_per_uav_step": wire_per_uav_step,
        "telemetry_message_bits": e_bits,
        "paper_bound_bits_per_uav_step": paper_bound_bits(peers, e_bits) if messages else 0.0,
    }


def run_figures(
    counters: Any,
    ledger: Ledger,
    wall_s: float,
    *,
    name: str,
    method: str,
    seed: int,
    n_agents: int,
    max_neighbours: int,
    sends: str,
    missed_telemetry: int,
    rejected: int,
    transport: str,
) -> dict[str, Any]:
    """What every run's summary holds, on either transport: the figures of its episodes
    (`counters`: the coordinator's HubCounters), the overhead of `ledger` beside the paper's
    bound, the run's identity (scenario `name`, `method`, `seed`, `n_agents`) and its pace."""
    n = n_agents
    steps = counters.world_steps
    exchanges = steps + counters.episodes_done
    out: dict[str, Any] = combine_episodes(counters.episode_summaries)
    out.update(overhead_figures(ledger, n, exchanges, sends, max_neighbours))
    out.update(
        agents=n,
        method=method,
        transport=transport,
        scenario=name,
        seed=seed,
        episodes=counters.episodes_done,
        steps=steps,
        steps_per_second=steps / wall_s if wall_s > 0 else 0.0,
        wall_s=wall_s,
        missed_actions=counters.missed_actions,
        missed_telemetry=missed_telemetry,
        rejected_messages=rejected,
        per_episode=counters.episode_summaries,
    )
    return out


def run_summary(hub: Any) -> dict[str, Any]:
    """The summary of the run `hub` (a HubProcess) ran, so far or whole.

    The agents' figures come from their final reports' `figures`: what the hub's ReportFence
    let through (protocol/report_fence.py). A figure it flagged is left out of every total and
    listed under `reports_flagged`; `accounting_complete` is false then, as it is when a
    report was lost or a batch of rows is missing or disagrees with its ledger."""
    ledger = hub.tally.ledger()  # from the rows the recording holds, not the ledgers
    figures = [r.get("figures") or {} for r in hub.reports.values()]
    missed_tel = sum(f.get("missed_telemetry", 0) for f in figures)
    agent_rejects = sum(f.get("rejected", 0) for f in figures)
    out = run_figures(
        hub.coord.counters,
        ledger,
        hub.wall_s,
        name=hub.scenario_name,
        method=hub.method,
        seed=hub.seed,
        n_agents=hub.n,
        max_neighbours=hub.world_cfg.comms.max_neighbours,
        sends=hub.sends,
        missed_telemetry=missed_tel,
        rejected=hub.rejects.total + agent_rejects,
        transport="zenoh",
    )
    c = hub.coord.counters
    agent_timing: dict[str, float] = {}
    for f in figures:
        for k, v in f.get("timing", {}).items():
            agent_timing[k] = agent_timing.get(k, 0.0) + float(v)
    problems = {e["event"] for e in hub.events} & {"report_gap", "report_mismatch"}
    out.update(
        absent_actions=c.absent_actions,
        stale_actions=c.stale_actions,
        duplicate_actions=c.duplicate_actions,
        impostor_messages=hub.impostors,
        impostor_actions=c.impostor_actions,
        hub_rejected=hub.rejects.total,
        agent_rejected=agent_rejects,
        rejected_by_cause={f"{k}/{r}": n for (k, r), n in hub.rejects.counts().items()},
        agent_rejected_by_cause=rejections_by_cause(
            {"rejected_by_cause": f.get("rejected_by_cause", {})} for f in figures
        ),
        joins=hub.joins,
        refused_joins=hub.refused_joins,
        refused_rebinds=dict(hub.rebinds.refused),  # id -> Joins refused: bound too often
        suppressed_events=hub.event_budget.suppressed,  # kind -> id -> events not kept
        agent_reports=len(hub.reports),
        reports_lost=hub.reports_lost,
        reports_flagged=hub.reports_flagged,
        accounting_complete=not (hub.reports_lost or hub.reports_flagged or problems),
        forged_ends=hub.forged_ends,
        late_telemetry=sum(f.get("late_telemetry", 0) for f in figures),
        events=hub.events,
        hub_timing_s=dict(hub.timing),
        episode_wall_s=[
            b - a
            for a, b in zip(
                hub.episode_starts,
                [*hub.episode_starts[1:], hub.t_start + hub.wall_s],
                strict=True,
            )
        ],
        agent_timing_s=agent_timing,
        hub_pid=os.getpid(),
        **security_figures(ledger, hub.secure),
        overhead_links=[
            [s, r, c["messages"], c["payload_bits"], c["wire_bits"]]
            for (s, r), c in ledger.per_link().items()
        ],
    )
    return out


def security_figures(ledger: Any, secure: bool) -> dict[str, Any]:
    """What security added to the telemetry on the wire, apart from the payload and Zenoh's
    framing (the `overhead_*` figures, which are the same with security on or off): per
    message the TLS record and the key's sender suffix (protocol/security.py)."""
    msgs = bits = 0
    for (s, _r), c in ledger.per_link().items():
        msgs += c["messages"]
        bits += 8 * c["messages"] * security_bytes(s, secure)
    return {
        "security": "mtls+acl" if secure else "off",
        "overhead_security_bits": bits,
        "security_bytes_per_message": bits / 8 / msgs if msgs else 0.0,
    }
