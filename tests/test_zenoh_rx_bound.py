"""A member's oversized messages (issue 23, item 10; docs/ZENOH.md, "Limits"), on loopback with a
real hub process and real Zenoh sessions.

Zenoh reassembles a fragmented message whole before any callback sees it, so the codec's size
check came after 10 MB were in the hub's memory (about 40 MB resident each). Every session now
sets `transport/link/rx/max_message_size` from the largest legal message it can be sent
(`zenoh_bus.rx_max_message_size`; the hub's: the largest report of its run): Zenoh drops a
longer message while its fragments arrive, and the hub never holds it.
"""

from __future__ import annotations

import sys
import time

import pytest
import zenoh
from test_hostile_members import KEYS, Member, scenario, until_hub_ends

from skycell.protocol.reports import report_max_bytes
from skycell.protocol.zenoh_bus import RX_MARGIN_BYTES, rx_max_message_size, zenoh_config
from skycell.tools.swarm.zenoh_swarm import Swarm

BIG = 10 * 2**20  # what issue 23 sent: 10 MB
N_BIG = 12
RSS_BOUND = 24 * 2**20  # the hub's growth over the flood; it was about 40 MB per message


def rss(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def test_every_session_bounds_what_zenoh_reassembles():
    """The bound is in the configuration Zenoh opens with, derived from the largest legal
    message (a Welcome for an agent, a run's largest report for the hub), not Zenoh's 1 GiB."""
    cfg = zenoh_config("peer", [], [])
    got = int(cfg.get_json("transport/link/rx/max_message_size"))
    assert got == rx_max_message_size() < 2 * 2**20  # a Welcome's scenario: about 1 MiB
    assert cfg.get_json("transport/shared_memory/enabled") == "false"  # it bypassed the bound
    big_run = report_max_bytes(8, 250, 1500)  # the paper's schedule: ~10 MB of ledger
    cfg = zenoh_config("peer", [], [], max_message_bytes=big_run)
    got = int(cfg.get_json("transport/link/rx/max_message_size"))
    assert got == big_run + RX_MARGIN_BYTES


@pytest.mark.slow
def test_oversized_messages_are_dropped_by_zenoh_and_the_hubs_memory_stays_bounded(tmp_path):
    """A member puts 12 reports of 10 MB (blocking, so its own queue drops none) and one of
    500 kB (under Zenoh's bound, over the hub's report limit). Zenoh delivers only the 500 kB
    one, which the codec refuses as `too_big`; the 10 MB ones never reach a callback, the
    hub's resident memory grows by less than 24 MB over the flood, and the run flies on. On
    the old configuration (1 GiB) all 13 reached the codec."""
    sw = Swarm(scenario(2, 40), workdir=tmp_path / "sw", log=None)
    members: list[Member] = []
    try:
        sw.start_hub()
        members = [Member(sw.endpoint, sw.credentials, j) for j in range(2)]
        for m in members:
            m.join()
        t_end = time.monotonic() + 60
        while not members[0].obs:  # the run is under way
            assert time.monotonic() < t_end, sw.logs()
            for m in members:
                m.pump(0.01)
        hub_pid = sw.hub.pid
        before = rss(hub_pid)
        limit = report_max_bytes(2, 1, 40)
        assert limit + 4096 < 500_000 < rx_max_message_size(limit) < BIG
        attacker = members[1]
        block = zenoh.CongestionControl.BLOCK

        def put(size: int) -> None:
            attacker.bus.session.put(
                KEYS.report(attacker.j), b"\x00" * size, attachment=attacker.att,
                congestion_control=block,
            )  # fmt: skip
            for m in members:
                m.pump(0.05)

        put(500_000)
        peak = before
        for _ in range(N_BIG):
            put(BIG)
            peak = max(peak, rss(hub_pid))
        for m in members:
            m.pump(1.0)
        peak = max(peak, rss(hub_pid))
        until_hub_ends(sw, members)
        out = sw.wait(timeout=30)
    finally:
        for m in members:
            m.close()
        sw.close()
    assert sw.hub_rc == 0 and out["steps"] == 40
    assert out["rejected_by_cause"].get("Report/too_big") == 1, out["rejected_by_cause"]
    assert peak - before < RSS_BOUND, (before, peak)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(pytest.main([__file__, "-q", "-n", "0"]))
