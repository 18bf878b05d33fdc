"""The Zenoh swarm (real processes on loopback) against the in-process reference.

Same seed, scenario and method, deadlines with slack: identical trajectories and identical
telemetry byte counts, link by link. Telemetry goes only to neighbours; MAD-DDQN and random
send nothing, MADDPG sends to all. The modelled wire bytes hold against the kernel's TCP
counters for the agent-to-agent sockets.
"""

from __future__ import annotations

import re
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from skycell.tools import scenario as sc
from skycell.tools.swarm.local_swarm import run_local
from skycell.tools.swarm.zenoh_swarm import Swarm

pytestmark = pytest.mark.slow

SMALL = ["users.0.count=40", "users.1.count=40", "episodes=1"]
SLACK = ["swarm.action_deadline_s=20.0", "swarm.telemetry_deadline_s=10.0"]


def scenario(method: str, n: int, steps: int, extra: list[str] = ()) -> sc.Scenario:
    return sc.load(
        "paper-gmm",
        [f"method={method}", f"uavs.count={n}", f"steps={steps}", "seed=7", *SMALL, *SLACK, *extra],
    )


def run_zenoh(s: sc.Scenario, tmp: Path, learn: bool = False, **kw) -> tuple[dict, np.ndarray]:
    traj = tmp / "traj.npy"
    with Swarm(s, workdir=tmp, learn=learn, hub_args=["--trajectory", str(traj)], **kw) as sw:
        sw.start()
        try:
            out = sw.wait(timeout=120)
        except Exception:
            print(sw.logs())
            raise
    return out, np.load(traj)


def links(ledger_links) -> dict[tuple[int, int], tuple[int, int, int]]:
    return {(s, r): (n, p, w) for s, r, n, p, w in ledger_links}


@pytest.mark.parametrize(
    "method,n,learn,extra",
    [
        ("random", 3, False, []),
        ("cmad", 4, False, []),
        # learning on: epsilon-greedy draws, replay and real gradient steps (batch 8)
        ("cmad", 3, True, ["ddqn.batch_size=8", "ddqn.learning_starts=8"]),
        ("maddpg", 3, False, []),
    ],
)
def test_same_trajectory_and_bytes_as_in_process(tmp_path, method, n, learn, extra):
    s = scenario(method, n, 25, extra)
    out, traj = run_zenoh(s, tmp_path, learn=learn)
    ref = run_local(s, learn=learn, record_trajectory=True)
    ref_traj = np.asarray([p for _e, _s, p in ref.trajectory])
    assert out["missed_actions"] == 0 and out["missed_telemetry"] == 0
    assert out["steps"] == ref.hub.counters.world_steps == 25
    assert traj.shape == ref_traj.shape
    assert np.array_equal(traj, ref_traj), "trajectories differ"
    tot = ref.ledger.totals()
    assert out["overhead_payload_bits"] == tot["payload_bits"]
    assert out["overhead_wire_bits"] == tot["wire_bits"]
    assert out["overhead_messages"] == tot["messages"]
    want = {
        k: (c["messages"], c["payload_bits"], c["wire_bits"])
        for k, c in ref.ledger.per_link().items()
    }
    assert links(out["overhead_links"]) == want
    ep = ref.hub.counters.episode_summaries[0]
    assert out["total_energy_j"] == pytest.approx(ep["total_energy_j"], rel=1e-12)
    assert out["coverage_pct"] == pytest.approx(ep["coverage_pct"], rel=1e-12)


def test_who_sends_to_whom(tmp_path, monkeypatch):
    """CMAD: only to agents that list the sender as a neighbour (checked message by message
    in the reference; the Zenoh swarm matches it link by link above); MAD: nothing; MADDPG:
    every other agent, every step."""
    import skycell.tools.swarm.local_swarm as ls
    from skycell.protocol.accounting import Ledger

    sent: list[tuple[int, int, int, int]] = []

    class Spy(Ledger):
        def record(self, episode, step, sender, receiver, payload_bytes, key, attachment_len=0):
            sent.append((episode, step, sender, receiver))
            super().record(episode, step, sender, receiver, payload_bytes, key, attachment_len)

    neighbours: dict[tuple[int, int, int], tuple[int, ...]] = {}

    def on_step(hub, info):
        for k in range(hub.world.U):
            neighbours[(hub.episode, int(info.step), k)] = hub.observation(k).neighbours

    monkeypatch.setattr(ls, "Ledger", Spy)
    run_local(scenario("cmad", 4, 20), on_step=on_step)
    assert sent
    for ep, st, j, k in sent:
        assert j in neighbours[(ep, st, k)], f"step {st}: {j} sent to {k}, not its neighbour"
    # every listed neighbour was sent to (nothing is lost in the reference)
    assert len(sent) == sum(len(v) for v in neighbours.values())
    # over Zenoh: MAD and random send nothing, MADDPG to every other agent
    for method in ("mad", "maddpg"):
        out, _ = run_zenoh(scenario(method, 3, 10), tmp_path / method)
        if method == "mad":
            assert out["overhead_messages"] == 0 and out["overhead_links"] == []
        else:
            got = links(out["overhead_links"])
            assert set(got) == {(a, b) for a in range(3) for b in range(3) if a != b}
            assert all(n == 11 for n, _p, _w in got.values())  # every step, 0..10


# ---- wire bytes against the kernel ----------------------------------------------------------
_SOCK = re.compile(r"(\S+):(\d+)\s+(\S+):(\d+)\s+users:\(\(\"[^\"]*\",pid=(\d+)")


def tcp_sent_by_pid() -> list[tuple[int, tuple[str, int], tuple[str, int], int]]:
    """(pid, local, peer, bytes_sent) of every established TCP socket (`ss -tinpH`)."""
    out = subprocess.run(
        ["ss", "-tinpH", "state", "established"], capture_output=True, text=True, check=True
    ).stdout
    rows = []
    lines = out.splitlines()
    for i, line in enumerate(lines):
        m = _SOCK.search(line)
        if not m:
            continue
        info = lines[i + 1] if i + 1 < len(lines) else ""
        b = re.search(r"bytes_sent:(\d+)", info) or re.search(r"bytes_sent:(\d+)", line)
        rows.append(
            (
                int(m.group(5)),
                (m.group(1), int(m.group(2))),
                (m.group(3), int(m.group(4))),
                int(b.group(1)) if b else 0,
            )
        )
    return rows


def agent_links_sent(agent_pids: set[int]) -> dict[tuple, int]:
    """bytes_sent of each socket from one agent process to another agent process."""
    rows = tcp_sent_by_pid()
    owner = {local: pid for pid, local, _peer, _b in rows}
    return {
        (pid, local, peer): sent
        for pid, local, peer, sent in rows
        if pid in agent_pids and owner.get(peer) in agent_pids and owner.get(peer) != pid
    }


def _wait_file(p: Path, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not p.exists():
        assert time.monotonic() < t_end, f"{p} never appeared"
        time.sleep(0.01)


@pytest.mark.parametrize("secure", [False, True], ids=["insecure", "secure"])
def test_wire_bytes_match_kernel_tcp_counters(tmp_path, secure):
    """Each agent-to-agent pair has its own TCP connection (peer mode), and between the
    hub's barrier before step 0 and the one after the last step those connections carry
    telemetry only (observations, actions and reports use the agent-hub connections). So the
    kernel's bytes_sent summed over them is the telemetry on the wire, against which the
    agents' ledgers (payload + key + 7 per put) plus, in a secure swarm, the security bytes
    (a TLS record and the key's sender suffix per put: protocol/security.py) must hold
    within 5 %."""
    s = scenario("cmad", 4, 40, ["swarm.lease_s=10.0"])  # keep-alives every 2.5 s
    bar = tmp_path / "barrier"
    bar.mkdir()
    with Swarm(s, workdir=tmp_path, hub_args=["--barrier", str(bar)], secure=secure) as sw:
        sw.start()
        _wait_file(bar / "ready")
        pids = {a.pid for a in sw.agents}
        before = agent_links_sent(pids)
        (bar / "go").touch()
        _wait_file(bar / "done")
        after = agent_links_sent(pids)
        (bar / "end").touch()
        out = sw.wait(timeout=60)
    assert before, "no agent-to-agent TCP connection found"
    assert set(after) == set(before), "connections changed during the run"
    kernel = sum(after[k] - before[k] for k in before)
    modelled = (out["overhead_wire_bits"] + out["overhead_security_bits"]) // 8
    assert out["missed_telemetry"] == 0 and modelled > 0
    # TLS record 22 + len("/j") + 1 framing byte; exactly what the kernel says (+0.00 %)
    assert (out["security_bytes_per_message"] == 25.0) == secure
    assert abs(kernel - modelled) <= 0.05 * modelled, (kernel, modelled)
    print(
        f"wire bytes: kernel {kernel}, modelled {modelled} ({(kernel - modelled) / modelled:+.2%})"
    )
