"""No message of the swarm is dropped when its processes fight for the CPU.

Zenoh drops a put that finds its link's transmit queue full for longer than
``wait_before_drop`` (1 ms by default, shorter than a scheduler time slice; the queue holds
two batches, an express put is one). With compose's layout, a router-mode hub forwarding every
agent's telemetry, that lost a telemetry message or an action in 3 runs of 4 with every
process on one core, and in about 1 run of 5 on a merely busy machine: each loss costs a whole
deadline and the run is no longer the in-process run. `zenoh_config` waits up to
`DROP_WAIT_US` instead (protocol/zenoh_bus.py); this holds it, on loopback, with the swarm on
one core.
"""

from __future__ import annotations

import json
import os

import pytest
from test_netns import WALL_CLOCK, golden_scenario

from skycell.protocol.zenoh_bus import DROP_WAIT_US, zenoh_config
from skycell.tools.swarm.zenoh_swarm import Swarm

pytestmark = pytest.mark.slow


def test_the_config_waits_for_room_instead_of_dropping():
    cfg = zenoh_config("client", [], ["tcp/127.0.0.1:7447"])
    cc = json.loads(cfg.get_json("transport/link/tx/queue/congestion_control"))
    assert cc["drop"]["wait_before_drop"] == DROP_WAIT_US >= 50_000  # microseconds


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="no CPU affinity here")
def test_router_swarm_on_one_core_misses_nothing(tmp_path):
    """tests/test_golden_run.py's run (learning on), router-mode hub and client agents, every
    process pinned to one core (they inherit this process's affinity while it is pinned)."""
    s = golden_scenario()
    mine = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(mine)})
    try:
        with Swarm(s, workdir=tmp_path, mode="client", learn=True) as sw:
            sw.start()
            try:
                out = sw.wait(timeout=240)
            except BaseException:
                print(sw.logs())
                raise
    finally:
        os.sched_setaffinity(0, mine)
    from skycell.tools.swarm.up import run_up

    ref = run_up(s, transport="local", learn=True, progress=False)
    assert (out["missed_telemetry"], out["missed_actions"]) == (0, 0)
    want = {k: v for k, v in ref.items() if k not in WALL_CLOCK}
    assert {k: out.get(k) for k in want} == want
