"""`skycell overhead RUN.mcap`: control overhead of a recorded run, beside the paper's bound.

From the recording's `/telemetry` channel (one row per telemetry message an agent sent:
sender, receiver, payload bytes, wire bytes): bits sent and received per UAV per step, totals,
payload vs wire, and the paper's analytic bound per UAV per step, (U - 1) E with E the mean
measured message size and U = U_L = 1 + the most neighbours a UAV listens to (CMAD-DDQN) or
U = U_G = the fleet (MADDPG); 0 for methods that send nothing (MAD-DDQN, random, hover, spread).
The figures are the same as the run summary's `overhead_*` keys (tools/swarm/up.py), over either
transport: over Zenoh the hub records the rows its agents report (protocol/reports.py).

A recording whose accounting is incomplete says so, and so does this report: the events
`report_lost` (an agent's final report never came, e.g. it was killed: what it sent after
`reported_through` is missing), `report_gap` (a batch of rows missing) and `report_mismatch`
(rows and the agent's own ledger disagree) are listed under `report_problems`, and
`complete` is false then (or when the file is truncated). So is `report_invalid` where the
hub refused a member's report or its rows (protocol/report_fence.py: a type, or a figure that
does not fit what the hub saw; its rows are then not in the recording): that member's share is
incomplete. A `report_invalid` of a final report's other figures alone (its counters, timing)
does not touch the overhead and is not listed here.

A damaged file (a CRC that fails, tools/recording/mcap_read.py) is refused with one line naming the
damaged part and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError

from skycell.protocol.accounting import paper_bound_bits
from skycell.protocol.recording import EVENTS, TELEMETRY, WORLD, RecordingVersionError
from skycell.protocol.security import security_bytes
from skycell.tools.pipe import stdout_gone
from skycell.tools.recording.mcap_read import open_recording

GLOBAL_METHODS = {"maddpg"}
REPORT_PROBLEMS = ("report_lost", "report_gap", "report_mismatch")


def report(path: str | Path) -> dict[str, Any]:
    """The overhead of the recording at `path`, streamed."""
    rec = open_recording(path)
    scenario = rec.scenario
    world = scenario.get("world") or {}
    n = int((world.get("uavs") or {}).get("count", 0))
    k_max = int((world.get("comms") or {}).get("max_neighbours", 6))
    method = str(scenario.get("method", rec.identity.get("method", "")))
    world_steps = 0
    per_step: dict[tuple[int, int], list[np.ndarray]] = {}
    sent = np.zeros((n, 3), dtype=np.int64)  # messages, payload bytes, wire bytes
    recv = np.zeros((n, 3), dtype=np.int64)
    peak_payload = np.zeros(n, dtype=np.int64)
    problems: list[dict[str, Any]] = []
    for topic, m in rec.decoded([WORLD, TELEMETRY, EVENTS]):
        if topic == WORLD:
            world_steps += 1  # an exchange: telemetry flows at the reset snapshot too
            continue
        if topic == EVENTS:
            kind = m.get("kind")
            if kind in REPORT_PROBLEMS or (
                kind == "report_invalid" and m.get("left_out") != "this figure"
            ):
                problems.append({k: v for k, v in m.items() if k != "wall_time"})
            continue
        key = (m["episode"], m["step"])
        rows = np.asarray(m["links"], dtype=np.int64).reshape(-1, 4)
        cell = per_step.setdefault(key, [np.zeros((n, 2), np.int64), np.zeros((n, 2), np.int64)])
        for s, r, p, w in rows:
            sent[s] += (1, p, w)
            recv[r] += (1, p, w)
            cell[0][s] += (p, w)
            cell[1][r] += (p, w)
    for cell in per_step.values():
        peak_payload = np.maximum(peak_payload, cell[0][:, 0])
    messages = int(sent[:, 0].sum())
    payload_bits = int(8 * sent[:, 1].sum())
    wire_bits = int(8 * sent[:, 2].sum())
    e_bits = payload_bits / messages if messages else 0.0
    if messages == 0:
        peers, bound = 1, 0.0
    else:
        peers = n if method in GLOBAL_METHODS else min(k_max, n - 1) + 1
        bound = paper_bound_bits(peers, e_bits)
    steps = world_steps
    # what the secure swarm's TLS and sender-naming keys added, apart (protocol/security.py);
    # the hub writes "security" into the recording's identity (absent: an older or local run)
    secure = rec.identity.get("security") == "mtls+acl"
    security_bits = int(sum(8 * int(sent[j, 0]) * security_bytes(j, secure) for j in range(n)))
    rows_out = []
    for (ep, st), (snd, rcv) in sorted(per_step.items()):
        rows_out.append(
            {
                "episode": ep,
                "step": st,
                "sent_payload_bits": (8 * snd[:, 0]).tolist(),
                "sent_wire_bits": (8 * snd[:, 1]).tolist(),
                "received_payload_bits": (8 * rcv[:, 0]).tolist(),
                "received_wire_bits": (8 * rcv[:, 1]).tolist(),
            }
        )
    return {
        "recording": str(path),
        "method": method,
        "agents": n,
        "steps": steps,  # telemetry exchanges: world records, the reset snapshots included
        "truncated": rec.truncated,
        "complete": not rec.truncated and not problems and not rec.corrupt,
        # chunks whose CRC failed: skipped, their steps named (tools/recording/mcap_read.py)
        "corrupt_chunks": [str(c) for c in rec.corrupt],
        "report_problems": problems,
        "overhead_messages": messages,
        "overhead_payload_bits": payload_bits,
        "overhead_wire_bits": wire_bits,
        "overhead_bits_per_uav_step": payload_bits / (n * steps) if n and steps else 0.0,
        "overhead_wire_bits_per_uav_step": wire_bits / (n * steps) if n and steps else 0.0,
        "security": "mtls+acl" if secure else "off",
        "overhead_security_bits": security_bits,
        "security_bytes_per_message": security_bits / 8 / messages if messages else 0.0,
        "telemetry_message_bits": e_bits,
        "bound_peers_U": peers,
        "paper_bound_bits_per_uav_step": bound,
        "peak_payload_bits_per_uav_step": int(8 * peak_payload.max()) if n else 0,
        "per_uav": [
            {
                "uav": j,
                "sent_messages": int(sent[j, 0]),
                "sent_payload_bits": int(8 * sent[j, 1]),
                "sent_wire_bits": int(8 * sent[j, 2]),
                "received_messages": int(recv[j, 0]),
                "received_payload_bits": int(8 * recv[j, 1]),
                "received_wire_bits": int(8 * recv[j, 2]),
            }
            for j in range(n)
        ],
        "per_step": rows_out,
    }


def format_report(r: dict[str, Any]) -> str:
    lines = [
        f"overhead of {r['recording']} ({r['method']}, {r['agents']} UAVs, {r['steps']} steps"
        + (", truncated" if r["truncated"] else "")
        + ")",
        *(_problem_line(p) for p in r.get("report_problems", ())),
        *(f"  corrupt: {c}" for c in r.get("corrupt_chunks", ())),
        f"  messages                   {r['overhead_messages']:,}",
        f"  payload                    {r['overhead_payload_bits']:,} bit",
        f"  on the wire                {r['overhead_wire_bits']:,} bit",
        f"  payload / UAV / step       {r['overhead_bits_per_uav_step']:,.1f} bit",
        f"  wire / UAV / step          {r['overhead_wire_bits_per_uav_step']:,.1f} bit",
        f"  security ({r['security']:<8})      {r['overhead_security_bits']:,} bit more on the "
        f"wire, {r['security_bytes_per_message']:.1f} B / message",
        f"  E (mean message)           {r['telemetry_message_bits']:,.1f} bit",
        f"  paper bound (U-1)E, U={r['bound_peers_U']:<3}  "
        f"{r['paper_bound_bits_per_uav_step']:,.1f} bit / UAV / step",
        f"  peak payload / UAV / step  {r['peak_payload_bits_per_uav_step']:,} bit",
        "  per UAV (sent / received payload bits):",
    ]
    for u in r["per_uav"]:
        lines.append(
            f"    UAV {u['uav']:<3} {u['sent_payload_bits']:>12,} / "
            f"{u['received_payload_bits']:>12,}"
        )
    return "\n".join(lines)


def _problem_line(p: dict[str, Any]) -> str:
    who = f"agent {p.get('agent')} (session {p.get('session')})"
    if p["kind"] == "report_lost":
        ep, st = p.get("reported_through", (-1, -1))
        after = f"after episode {ep} step {st}" if st >= 0 else "at all"
        return f"  INCOMPLETE: {who} never sent its final report: its telemetry {after} is missing"
    if p["kind"] == "report_gap":
        return f"  INCOMPLETE: {who}: report batch {p.get('expected_seq')} missing"
    if p["kind"] == "report_invalid":
        return (
            f"  INCOMPLETE: {who}: the hub refused {p.get('left_out')} of a report, "
            f"{p.get('field')} ({p.get('reason')}): {p.get('detail')}"
        )
    return f"  MISMATCH: {who}: rows {p.get('rows')} vs its ledger {p.get('ledger')}"


def plot(r: dict[str, Any], out: str | Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9, 4.5))
    rows = r["per_step"]
    x = np.arange(len(rows))
    if rows:
        sent = np.asarray([row["sent_payload_bits"] for row in rows])
        for j in range(sent.shape[1]):
            ax.plot(x, sent[:, j], lw=0.8, label=f"UAV {j}")
        wire = np.asarray([row["sent_wire_bits"] for row in rows]).mean(axis=1)
        ax.plot(x, wire, "k--", lw=1.2, label="mean on the wire")
    ax.axhline(
        r["paper_bound_bits_per_uav_step"],
        color="r",
        lw=1.5,
        label=f"paper bound (U-1)E, U={r['bound_peers_U']}",
    )
    ax.set_xlabel("step (with telemetry)")
    ax.set_ylabel("bits sent per UAV per step")
    ax.set_title(f"control overhead: {r['method']}, {r['agents']} UAVs")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    plt.close(fig)
    return out


def cmd_overhead(args: argparse.Namespace) -> int:
    path = Path(args.recording)
    if not path.is_file():
        print(f"skycell overhead: no such recording: {path}", file=sys.stderr)
        return 2
    try:
        r = report(path)
    except (McapError, RecordingVersionError) as exc:  # one line naming the damaged part
        print(f"skycell overhead: {exc}", file=sys.stderr)
        return 2
    try:
        if args.json:
            full = r if args.per_step else {k: v for k, v in r.items() if k != "per_step"}
            print(json.dumps(full, indent=2))
        else:
            print(format_report(r))
        if args.plot:
            print(f"wrote {plot(r, args.plot)}", file=sys.stderr if args.json else sys.stdout)
        sys.stdout.flush()
    except BrokenPipeError:  # `skycell overhead RUN.mcap | head`
        return stdout_gone()
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("overhead", help="control overhead of a recorded run vs the paper's bound")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument("--per-step", action="store_true", help="with --json: every step's bits")
    p.add_argument("--plot", metavar="OUT.png", help="plot bits per UAV per step")
    p.set_defaults(func=cmd_overhead)
