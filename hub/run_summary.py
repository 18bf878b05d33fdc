"""The Zenoh hub's run summary: the in-process swarm's keys (tools/up.summarise_run, given
to the hub as `summarise`) and what only a hub over a network knows: membership, refused and
impostor messages, reports lost, per-episode wall time, timing, the security bytes apart.

Kept apart from hub/process.py, which runs the steps; this module only reads what the
HubProcess gathered, so a summary so far (a stopped run) and a whole one are built the same
way.
"""

from __future__ import annotations

import os
from typing import Any

from skycell.protocol.reports import rejections_by_cause
from skycell.protocol.security import security_bytes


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
    out = hub.summarise(
        hub.coord.counters,
        ledger,
        hub.wall_s,
        hub.sends,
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
