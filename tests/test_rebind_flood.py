"""A member rebinding its id over and over (issue 23, item 6; hub/rebinds.py), on loopback with a
real hub process and real Zenoh sessions.

While agent 1 was gone, a holder of its certificate put Joins naming a new "session" each time
(the session a Join names is the sender's claim) and the hub bound id 1 to every one: 5,000
binds in 5 s, joins 5,003, a summary.json of 3.1 MB and 9,999 log lines. Now binds of one id
are rate-limited (a burst of REBIND_BURST, then one every REBIND_EVERY_S) and the events kept
per id are capped with the rest counted, so the summary, the log and the hub's tables stay
bounded, and the real agent 1 still gets its id back and flies.
"""

from __future__ import annotations

import sys
import time

import pytest
from test_hostile_members import KEYS, Member, scenario, until_hub_ends

from skycell.hub.rebinds import EVENTS_PER_ID, REBIND_BURST, REBIND_EVERY_S, RebindLimit
from skycell.protocol.codec import decode, encode
from skycell.protocol.messages import Join
from skycell.tools.swarm.zenoh_swarm import Swarm

FLOOD_S = 5.0


class Holder(Member):
    """Agent 1's certificate; welcomed only by the Welcome of its own session (the flood's
    Welcomes go to agent 1's key too)."""

    def _on_welcome(self, _key: str, payload: bytes) -> None:
        w = decode(payload)
        self.welcomed = self.welcomed or (w.agent == self.j and w.session == self.zid)


def test_the_limit_refills_one_bind_per_interval():
    now = [0.0]
    lim = RebindLimit(burst=4, every_s=2.0, clock=lambda: now[0])
    assert [lim.allow(1) for _ in range(6)] == [True] * 4 + [False] * 2
    assert lim.allow(2)  # per id
    now[0] += 2.0
    assert lim.allow(1) and not lim.allow(1)
    now[0] += 1000.0  # the bucket holds no more than the burst
    assert [lim.allow(1) for _ in range(5)] == [True] * 4 + [False]
    assert lim.refused == {1: 4}


@pytest.mark.slow
def test_a_certificate_holder_cannot_rebind_its_id_without_bound(tmp_path):
    """Member 0 joins and waits; the holder of agent 1's certificate floods Joins, each with a
    new session name, for 5 s while agent 1 is gone, then joins as itself and flies. The hub
    binds id 1 at most burst + 5 s / interval times, the rest are refused and counted, events
    are capped per id, and the summary and the hub's log stay small."""
    sw = Swarm(scenario(2, 10), workdir=tmp_path / "sw", log=None)
    members: list[Member] = []
    sent = 0
    try:
        sw.start_hub()
        members = [Member(sw.endpoint, sw.credentials, 0), Holder(sw.endpoint, sw.credentials, 1)]
        members[0].join()
        holder = members[1]
        t_end = time.monotonic() + FLOOD_S
        while time.monotonic() < t_end:
            fake = f"{holder.zid[:24]}{sent:08x}"
            join = encode(Join(session=fake, method="any", wanted=1))
            holder.bus.publish(KEYS.join_as(1), join, attachment=fake.encode())
            sent += 1
            if sent % 10 == 0:  # about what issue 23 sent: 1,000 a second
                for m in members:
                    m.bus.pump(0.0)
                time.sleep(0.008)
        holder.join()  # the real agent 1's Join (repeated each 0.2 s) gets in
        until_hub_ends(sw, members)
        out = sw.wait(timeout=30)
    finally:
        for m in members:
            m.close()
        sw.close(keep_dir=True)
    assert sent > 2000, sent  # the flood was a flood
    assert sw.hub_rc == 0 and out["steps"] == 10
    assert out["impostor_actions"] == 0 and out["missed_actions"] == 0  # the real 1 flew
    bound_max = REBIND_BURST + int(FLOOD_S / REBIND_EVERY_S) + 4  # + the real join's wait
    assert 2 <= out["joins"] <= min(1 + bound_max, 16), out["joins"]  # it was 5,003
    refused = int(out["refused_rebinds"]["1"])
    assert refused == out["rejected_by_cause"]["Join/rebind_rate"] >= 1000  # most of them
    joins_kept = [e for e in out["events"] if e["event"] == "join" and e["agent"] == 1]
    assert len(joins_kept) <= EVENTS_PER_ID
    lost = [e for e in out["events"] if e["event"] == "report_lost"]
    assert len(lost) <= EVENTS_PER_ID
    assert sw.summary_path.stat().st_size < 100_000  # it was 3.1 MB
    log_lines = (sw.dir / "hub.log").read_text(errors="replace").splitlines()
    assert len(log_lines) < 200, len(log_lines)  # it was 9,999


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
