"""Agents' telemetry reports (protocol/reports.py): rows round-trip exactly, bad reports are
refused by field, and the hub's tally sees gaps, mismatches and lost reports, and gives the
same ledger as the agents' own."""

from __future__ import annotations

import random

import msgpack
import numpy as np
import pytest

from skycell.protocol.accounting import Ledger
from skycell.protocol.errors import ProtocolError
from skycell.protocol.keys import telemetry
from skycell.protocol.reports import (
    TelemetryTally,
    decode_report,
    encode_report,
    pack_rows,
    unpack_rows,
)

N = 5


def agent_ledger(j: int, steps: int, seed: int, episode: int = 0) -> Ledger:
    """Agent j's ledger of a random run, its rows on."""
    rng = random.Random(seed)
    led = Ledger()
    led.rows = []
    for t in range(steps):
        size = rng.randint(20, 200)  # past 128 bytes: one more wire byte
        for k in rng.sample([k for k in range(N) if k != j], rng.randint(0, N - 1)):
            led.record(episode, t, j, k, size, telemetry(k))
    return led


def test_rows_round_trip_exactly():
    led = agent_ledger(2, 30, seed=1)
    rows = unpack_rows(pack_rows(led.rows), 2, N)
    assert rows.dtype == np.int64 and rows.shape == (len(led.rows), 6)
    assert rows.tolist() == [list(r) for r in led.rows]
    assert len(pack_rows(led.rows)) == 24 * len(led.rows)
    assert unpack_rows(pack_rows([]), 2, N).shape == (0, 6)


@pytest.mark.parametrize(
    "row,field",
    [
        ((0, 3, 1, 0, 30, 43), "rows.sender"),  # agent 1's row in agent 2's report
        ((0, 3, 2, 2, 30, 43), "rows.receiver"),  # to itself
        ((0, 3, 2, N, 30, 43), "rows.receiver"),  # no such agent
        ((0, 3, 2, 0, -1, 43), "rows.payload_bytes"),
        ((-1, 3, 2, 0, 30, 43), "rows.episode"),
        ((0, 3, 2, 0, 30, 29), "rows.wire_bytes"),  # fewer wire bytes than payload
        ((0, 1, 2, 0, 30, 43), "rows.step"),  # before the row above it
    ],
)
def test_bad_rows_are_refused_by_field(row, field):
    good = (0, 2, 2, 0, 30, 43)
    with pytest.raises(ProtocolError) as exc:
        unpack_rows(pack_rows([good, row]), 2, N)
    assert exc.value.kind == "Report" and exc.value.field == field
    assert field in str(exc.value)


def test_bad_reports_are_refused_by_field():
    ok = encode_report("telemetry", 1, "s1", 0, (0, 4), [(0, 4, 1, 0, 30, 43)])
    assert decode_report(ok, 1, N)["through"] == (0, 4)
    cases = {
        b"\xc1 junk": "bytes",
        msgpack.packb([1, 2]): "bytes",
        ok: "agent",  # read from agent 3's key
        encode_report("telemetry", 1, "s1", 0, (0, 3), [(0, 4, 1, 0, 30, 43)]): "through",
        msgpack.packb({"agent": 1, "kind": "hello"}): "kind",
        msgpack.packb({"agent": 1, "kind": "telemetry", "seq": -2}): "seq",
        msgpack.packb({"agent": 1, "kind": "telemetry", "rows": b"\0" * 23}): "rows",
        msgpack.packb({"agent": 1, "kind": "telemetry", "rows": [1, 2]}): "rows",
        msgpack.packb({"agent": 1, "kind": "final", "ledger": {"links": 3}}): "ledger",
    }
    for payload, field in cases.items():
        with pytest.raises(ProtocolError) as exc:
            decode_report(payload, 3 if payload is ok else 1, N)
        assert exc.value.field == field, (payload, exc.value)
    with pytest.raises(ValueError, match="report kind"):
        encode_report("partial", 1, "s1", 0, (0, 0), [])


def ship(led: Ledger, j: int, session: str, every: int) -> list[bytes]:
    """Agent j's reports as the agent process sends them: batches every `every` steps, the
    rest with its final report."""
    out, seq, batch, through = [], 0, [], (-1, -1)
    for r in led.rows:
        if batch and r[1] // every != batch[-1][1] // every:
            through = (0, batch[-1][1])
            out.append(encode_report("telemetry", j, session, seq, through, batch))
            seq, batch = seq + 1, []
        batch.append(r)
    through = max(through, tuple(batch[-1][:2]) if batch else through)
    out.append(encode_report("final", j, session, seq, through, batch, ledger=led.to_dict()))
    return out


def test_tally_gives_the_agents_ledger_and_flags_what_is_missing():
    leds = {j: agent_ledger(j, 45, seed=j) for j in range(N)}
    tally = TelemetryTally(N)
    events = []
    for j, led in leds.items():
        for payload in ship(led, j, f"s{j}", every=20):
            events += tally.add(f"s{j}", decode_report(payload, j, N))
    assert events == []
    assert tally.missing({f"s{j}": j for j in range(N)}) == []
    want = Ledger.merged(leds.values())
    got = tally.ledger()
    assert got.totals() == want.totals() and got.totals()["messages"] > 0
    assert got.per_link() == want.per_link()
    assert got.per_agent() == want.per_agent()


def test_tally_gap_mismatch_and_lost():
    led = agent_ledger(1, 60, seed=3)
    reports = ship(led, 1, "s1", every=20)
    assert len(reports) == 3
    tally = TelemetryTally(N)
    assert tally.add("s1", decode_report(reports[0], 1, N)) == []
    # batch 1 lost in transit: the final report shows the gap, and rows and ledger disagree
    events = tally.add("s1", decode_report(reports[2], 1, N))
    assert [e["kind"] for e in events] == ["report_gap", "report_mismatch"]
    assert events[0]["expected_seq"] == 1 and events[0]["got_seq"] == 2
    assert events[1]["rows"][0] < events[1]["ledger"][0] == led.totals()["messages"]
    # agent 2's session sent one batch and was killed: its final report is lost
    led2 = agent_ledger(2, 30, seed=4)
    first = ship(led2, 2, "s2", every=20)[0]
    tally.add("s2", decode_report(first, 2, N))
    lost = tally.missing({"s1": 1, "s2": 2, "s3": 3})
    assert [(e["agent"], e["session"]) for e in lost] == [(2, "s2"), (3, "s3")]
    n20 = sum(1 for r in led2.rows if r[1] < 20)
    assert lost[0]["reported_through"] == [0, max(r[1] for r in led2.rows if r[1] < 20)]
    assert lost[0]["recorded_messages"] == n20 > 0
    assert lost[0]["recorded_payload_bits"] == 8 * sum(r[4] for r in led2.rows if r[1] < 20)
    assert lost[1]["reported_through"] == [-1, -1] and lost[1]["recorded_messages"] == 0


FINAL = {"counters": {"missed_telemetry": 1, "late_telemetry": 0}, "rejected": 0,
         "rejected_by_cause": {}, "timing": {"compute_s": 0.1, "steps": 3}}  # fmt: skip


def final(j: int, **fields) -> bytes:
    fields = {"ledger": Ledger().to_dict(), **FINAL, **fields}
    return encode_report("final", j, "s", 0, (-1, -1), [], **fields)


@pytest.mark.parametrize(
    "fields,field",
    [
        ({"counters": "lots"}, "counters"),
        ({"counters": {"missed_telemetry": "lots"}}, "counters.missed_telemetry"),
        ({"counters": {"missed_telemetry": 1.5}}, "counters.missed_telemetry"),
        ({"timing": {"compute_s": [1.0, 2.0]}}, "timing.compute_s"),
        ({"timing": {"compute_s": "fast"}}, "timing.compute_s"),
        ({"timing": {"compute_s": float("nan")}}, "timing.compute_s"),
        ({"timing": [1, 2]}, "timing"),
        ({"rejected": "many"}, "rejected"),
        ({"rejected": True}, "rejected"),
        ({"rejected_by_cause": {"Telemetry/range": "x"}}, "rejected_by_cause.Telemetry/range"),
        ({"ledger": {**Ledger().to_dict(), "links": [[1, 0, 1.5, 30, 43]]}}, "ledger.links"),
    ],
)
def test_a_final_reports_figures_of_the_wrong_type_are_refused_by_field(fields, field):
    """Issue 23, item 1: these reached the hub's summary, which raised on them."""
    assert decode_report(final(1), 1, N)["counters"]["missed_telemetry"] == 1
    with pytest.raises(ProtocolError) as exc:
        decode_report(final(1, **fields), 1, N)
    assert exc.value.field == field and exc.value.reason == "type", exc.value


def _obs(j: int, step: int, audience: tuple[int, ...], neighbours: tuple[int, ...] = ()):
    from skycell.protocol.messages import Observation

    return Observation(episode=0, step=step, agent=j, pos=(1.0, 1.0, 100.0), score=0,
                       energy=1.0, energy_used=1.0, energy_left=1.0, alive=True, executed=True,
                       neighbours=neighbours, audience=audience, neighbourhood_score=0,
                       score_free=0, fairness_free=1.0, n_users=10, done=False)  # fmt: skip


def test_the_fence_holds_rows_and_figures_against_what_the_hub_published():
    """Issue 23, item 2, without a network: protocol/report_fence.py refuses every row and
    figure that no agent of the run could have sent, naming the field."""
    from skycell.protocol.report_fence import ReportFence

    fence = ReportFence(N, "sc", "neighbours")
    fence.joined("s1", 1)  # before step 0
    for t in range(10):  # agent 1 is told to send to 0 and 2, to wait for 0
        fence.on_step(0, t, [_obs(j, t, (0, 2) if j == 1 else (), (0,) if j == 1 else ())
                             for j in range(N)])  # fmt: skip

    def row(step, rcv=0, pay=40, wire=None):
        return (0, step, 1, rcv, pay, pay + len(telemetry(rcv)) + 7 if wire is None else wire)

    def check(rows, through=None, session="s1"):
        through = through or (0, max(r[1] for r in rows))
        rep = decode_report(encode_report("telemetry", 1, session, 0, through, rows), 1, N)
        err = fence.check_rows(session, rep)
        return None if err is None else err.field

    assert check([row(0), row(0, 2), row(1)]) is None
    cases = [
        ([row(1)], "rows.step"),  # step 1 already reported
        ([row(4, pay=2**31 - 1, wire=2**31 - 1)], "rows.payload_bytes"),
        ([row(4, wire=10**6)], "rows.wire_bytes"),
        ([row(4), row(4)], "rows.receiver"),  # twice to 0 in one step
        ([row(4, rcv=3)], "rows.receiver"),  # 3 is not in its audience
        ([row(12)], "through"),  # the hub published steps 0..9 only
    ]
    for rows, field in cases:
        assert check(rows) == field, (rows, field)
    assert check([row(2)]) is None  # refused rows moved nothing
    fence.joined("s2", 1)  # a later session of agent 1: nothing before its Welcome
    assert check([row(3)], session="s2") == "rows.step"
    fence.on_step(0, 10, [_obs(j, 10, (0,) if j == 1 else ()) for j in range(N)])
    assert check([row(10)], session="s2") is None
    # a final report's figures: what passes is kept, each that does not is named
    rep = decode_report(final(1), 1, N)
    figures, bad = fence.check_final("s1", rep)
    assert bad == [] and figures["missed_telemetry"] == 1 and figures["timing"]["steps"] == 3
    lies = {
        "counters": {"missed_telemetry": 10**12, "late_telemetry": -1},
        "rejected": -(10**9),
        "timing": {"compute_s": 1e300, "steps": 10**6},
    }
    figures, bad = fence.check_final("s1", decode_report(final(1, **lies), 1, N))
    assert {e.field for e in bad} == {
        "counters.missed_telemetry", "counters.late_telemetry", "rejected", "timing.compute_s",
        "timing.steps",
    }  # fmt: skip
    assert all(e.reason == "implausible" for e in bad)
    assert "missed_telemetry" not in figures and "rejected" not in figures
    assert figures["timing"] == {}
    no_counters = {k: v for k, v in FINAL.items() if k != "counters"}
    rep = decode_report(encode_report("final", 1, "s1", 0, (-1, -1), [],
                                      ledger=Ledger().to_dict(), **no_counters), 1, N)  # fmt: skip
    assert [e.field for e in fence.check_final("s1", rep)[1]] == ["counters"]
