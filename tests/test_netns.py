"""The swarm across hosts: compose.yaml's layout on Linux network namespaces (tests/_netns.py),
every process on its own address, mutual TLS between them.

compose.yaml has no separate Zenoh router: the hub is the router (a Python session in router
mode listening on tls/0.0.0.0:7447) and the agents are clients connected only to it, listening
on nothing. Mirrored here as it is: host ``hub`` (10.77.0.1) runs `skycell hub --mode router
--listen tls/10.77.0.1:7447`, host ``agent-i`` (10.77.0.(i+2)) runs `skycell agent --mode
client --connect tls/10.77.0.1:7447 --listen none`, each with its own certificate from
`skycell credentials init` (made with ``--host 10.77.0.1``, as one would for a real hub).
Telemetry goes agent -> the hub's router -> agent, over the switch.

0. The harness: cuts cut, heals heal, nothing is left behind, and it says why it cannot work
   where it cannot.
1. A seeded CMAD run (learning on) across the hosts ends with the in-process run's summary, bit
   for bit (the keys tests/test_golden_run.py holds, wall clock aside).
2. One agent's cable pulled mid-run: the hub marks it gone within its lease and the swarm goes
   on; plugged back in, the agent rejoins with its id and flies to the end. A short cut is
   survived by the agent process itself (its session reconnects); a cut longer than the agent's
   grace for a vanished hub ends it with status 4, and it comes back as compose's
   ``restart: on-failure`` brings it back, with the same certificate: the same id.
3. The hub's cable pulled: every agent ends on its own within a bounded time, status 4 ("the
   hub is gone"), and no process is left on any agent host; the hub, alone, stops on SIGTERM.

Each test takes 12 to 55 s on a shared 2-core machine; they need root and skip, saying why,
where network namespaces cannot be made.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest
from _netns import NOT_SELECTED, PREFIX, SUBNET, Network, namespaces, selected, unavailable

from skycell.agent.process import HUB_GRACE_S
from skycell.tools import scenario as sc
from skycell.tools.swarm.zenoh_swarm import Swarm, skycell_cmd

pytestmark = [pytest.mark.slow, pytest.mark.skipif(not selected(), reason=NOT_SELECTED)]

PORT = 7447
LEASE_S = 1.0
HUB_GONE_RC = 4  # `skycell agent`'s status when the hub's token stayed gone (docs/ZENOH.md)
ZENOH_OPEN_TIMEOUT_S = 10.0  # Zenoh's transport/unicast/open_timeout default, measured here
# from a cut to an agent's exit: the lease, the agent's grace for a vanished hub, then Zenoh's
# session close waits for its reconnection attempt to the unreachable hub to time out
# (docs/ZENOH.md, "Across hosts"); with room for a loaded machine
LEAVE_BOUND_S = LEASE_S + HUB_GRACE_S + ZENOH_OPEN_TIMEOUT_S + 4.0
# the short cut's longest: the agent leaves once the hub's token has been gone HUB_GRACE_S,
# which it sees a lease after the cut; heal with 0.8 s to spare
CUT1_MAX_S = LEASE_S + HUB_GRACE_S - 0.8
WALL_CLOCK = {"steps_per_second", "wall_s", "transport"}


@pytest.fixture(scope="module")
def netns_ok() -> None:
    why = unavailable()
    if why is not None:
        pytest.skip(why)


@pytest.fixture
def network(netns_ok):
    """`make(hosts)` -> a Network, deleted (with whatever still runs on it) after the test."""
    made: list[Network] = []

    def make(hosts: Sequence[str]) -> Network:
        made.append(Network(hosts))
        return made[-1]

    yield make
    for net in made:
        net.close()
        assert not [ns for ns in namespaces() if ns.startswith(net.tag)], "namespaces left"


class NetSwarm(Swarm):
    """compose.yaml's swarm on a `Network`: the router-mode hub on host ``hub``, agent i a
    client on host ``agent-i``. Every process is a fresh interpreter started with `ip netns
    exec` (no fork server: it would run in the tests' namespace)."""

    def __init__(self, scenario: Any, net: Network, workdir: Path, **kw: Any):
        super().__init__(scenario, workdir=workdir, mode="client", fork=False, **kw)
        self.net = net
        self.port = PORT
        self.steps_done = -1
        hub = net.addr("hub")
        self.endpoint = f"{'tls' if self.secure else 'tcp'}/{hub}:{PORT}"
        if self.secure:  # as for real hosts: the hub's address in every certificate
            self.credentials = workdir / "credentials"
            subprocess.run(
                [*skycell_cmd(), "credentials", "init", str(self.credentials), "--agents",
                 str(self.n), "--host", hub, "--days", "1", "--force"],
                check=True, capture_output=True, timeout=60,
            )  # fmt: skip

    def start_hub(self) -> subprocess.Popen:
        scen = self.dir / "scenario.json"
        scen.write_text(json.dumps(self.scenario.to_dict()))
        cmd = skycell_cmd() + [
            "hub", "--scenario-json", str(scen), "--mode", "router", "--listen", self.endpoint,
            "--summary-json", str(self.summary_path), "--exit-with-parent",
            *self.credential_args("hub"), *self.hub_args,
        ]  # fmt: skip
        self.hub = subprocess.Popen(
            self.net.cmd("hub", [*cmd, "--progress"]), stdout=subprocess.PIPE,
            stderr=open(self.dir / "hub.log", "wb"),  # noqa: SIM115 - the child owns it
            stdin=subprocess.DEVNULL, process_group=0, text=True,
        )  # fmt: skip
        self.pgid = self.hub.pid
        threading.Thread(target=self._read_progress, args=(self.hub.stdout,), daemon=True).start()
        return self.hub

    def _read_progress(self, stdout: Any) -> None:
        try:
            for line in stdout:
                if line.startswith("@progress "):
                    self.steps_done = int(line.split()[2])
        except (ValueError, OSError):  # closed by `close` while the hub still ran
            pass

    def wait_steps(self, steps: int, timeout: float = 60.0) -> None:
        """Until the hub has run `steps` steps (its --progress lines, a few per second)."""
        t_end = time.monotonic() + timeout
        while self.steps_done < steps:
            assert self.hub.poll() is None, f"the hub exited:\n{self.logs()}"
            assert time.monotonic() < t_end, f"stuck at step {self.steps_done} < {steps}"
            time.sleep(0.02)

    def spawn_agent(
        self, extra: Sequence[str] = (), name: str | None = None, host: str | None = None
    ) -> subprocess.Popen:
        i = len(self.agents)
        host = host or f"agent-{i}"
        name = name or f"agent-{i}"  # its log and health file: agent-(spawn index)
        # as compose.yaml: a secure agent's id is its certificate's; an insecure one keeps
        # its id in a file on its host, to ask for it again after a restart
        keep = [] if self.secure else ["--id-file", str(self.dir / f"{host}.idfile")]
        extra = ["--health-file", str(self.dir / f"{name}.id"), *keep, *extra]
        p = subprocess.Popen(
            self.net.cmd(host, self.agent_cmd(extra, i)),
            stdout=open(self.dir / f"{name}.log", "wb"),  # noqa: SIM115
            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, process_group=0,
        )  # fmt: skip
        self.agents.append(p)
        return p


def hosts(n: int) -> list[str]:
    return ["hub", *(f"agent-{i}" for i in range(n))]


def events(out: dict, kind: str, agent: int | None = None) -> list[dict]:
    return [
        e
        for e in out["events"]
        if e["event"] == kind and (agent is None or e.get("agent") == agent)
    ]


def connections(net: Network, host: str) -> set[tuple[str, str]]:
    """(local, peer) address:port of every established TCP connection on `host`."""
    out = subprocess.run(
        net.cmd(host, ["ss", "-tnH", "state", "established"]),
        capture_output=True, text=True, check=True, timeout=20,
    ).stdout  # fmt: skip
    return {(f[-2], f[-1]) for f in (line.split() for line in out.splitlines()) if len(f) >= 4}


def listening(net: Network, host: str) -> set[str]:
    out = subprocess.run(
        net.cmd(host, ["ss", "-tlnH"]), capture_output=True, text=True, check=True, timeout=20
    ).stdout
    return {line.split()[3] for line in out.splitlines() if line.strip()}


def wait_file(path: Path, sw: Swarm, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not path.exists():
        assert sw.hub.poll() is None, f"the hub exited:\n{sw.logs()}"
        assert time.monotonic() < t_end, f"no {path.name} after {timeout} s:\n{sw.logs()}"
        time.sleep(0.05)


def can_connect(net: Network, src: str, dst: str, port: int) -> bool:
    """A TCP connection from host `src` to `dst`:`port` within a second."""
    code = f"import socket; socket.create_connection(({net.addr(dst)!r}, {port}), 1)"
    cmd = net.cmd(src, [sys.executable, "-c", code])
    return subprocess.run(cmd, capture_output=True, timeout=30).returncode == 0


def test_the_network_cuts_heals_and_cleans_up(network, tmp_path):
    """The harness itself: hosts reach each other across the switch, and the tests' own
    namespace holds nothing of the network; a cut host reaches nobody and nobody reaches it,
    until healed; a crashed run's namespaces are
    deleted by the next run, a live run's are not; and it says why where it cannot work."""
    p = subprocess.Popen(["true"])  # its pid is a crashed run's: gone
    p.wait()
    crashed = f"{PREFIX}-{p.pid}-0-agent-0"
    mine = f"{PREFIX}-{os.getpid()}-999-agent-0"  # this (live) process's
    for ns in (crashed, mine):
        subprocess.run(["ip", "netns", "add", ns], check=True)
    try:
        net = network(["hub", "agent-0", "agent-1"])
        assert crashed in net.cleaned and crashed not in namespaces()
        assert mine in namespaces()
    finally:
        subprocess.run(["ip", "netns", "del", mine], check=False)
    server = subprocess.Popen(
        net.cmd("hub", [sys.executable, "-c", SERVER.format(addr=net.addr("hub"), port=PORT)])
    )
    try:
        t_end = time.monotonic() + 30
        while not can_connect(net, "agent-0", "hub", PORT):
            assert time.monotonic() < t_end, "no connection across the switch"
        # nothing of it in the tests' own namespace: no address, no route (a connection from
        # there may still succeed: a sandbox's gateway may answer any address)
        assert (
            SUBNET + "."
            not in subprocess.run(
                ["ip", "-4", "addr"], capture_output=True, text=True, check=True
            ).stdout
        )
        route = ["ip", "route", "show", f"{SUBNET}.0/24"]
        assert not subprocess.run(route, capture_output=True, text=True, check=True).stdout
        net.cut("agent-0")
        assert not can_connect(net, "agent-0", "hub", PORT)
        assert can_connect(net, "agent-1", "hub", PORT)  # the others are not cut
        net.heal("agent-0")
        assert can_connect(net, "agent-0", "hub", PORT)
        assert net.pids("hub") == [server.pid]
    finally:
        net.close()
    assert server.wait(timeout=10) == -signal.SIGKILL  # closing killed what ran on the hosts
    assert not [ns for ns in namespaces() if ns.startswith(net.tag)]
    if shutil.which("setpriv"):  # the reason a test skips with, as someone who is not root
        res = subprocess.run(
            ["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", sys.executable,
             "-c", "import _netns; print(_netns.unavailable())"],
            capture_output=True, text=True, timeout=60, cwd=Path(__file__).parent,
        )  # fmt: skip
        assert res.stdout.strip() == "network namespaces need root (euid 65534)", res.stderr


SERVER = """
import socket
s = socket.create_server(({addr!r}, {port}))
while True:
    s.accept()[0].close()
"""


def golden_scenario() -> sc.Scenario:
    """tests/test_golden_run.py's run (4 agents, 2 x 40 steps, seed 7, learning on), with
    deadlines no loaded machine misses (the summary does not hold them)."""
    return sc.load(
        "paper-gmm",
        [
            "method=cmad", "uavs.count=4", "steps=40", "episodes=2", "seed=7",
            "users.0.count=100", "users.1.count=100",
            "ddqn.batch_size=32", "ddqn.learning_starts=32",
            "swarm.action_deadline_s=20.0", "swarm.telemetry_deadline_s=10.0",
        ],
    )  # fmt: skip


def test_seeded_run_across_hosts_equals_the_in_process_run(network, tmp_path):
    s = golden_scenario()
    n = s.world.uavs.count
    net = network(hosts(n))
    hub = net.addr("hub")
    barrier = tmp_path / "barrier"
    barrier.mkdir()
    with NetSwarm(s, net, tmp_path, learn=True, hub_args=["--barrier", str(barrier)]) as sw:
        sw.start()
        try:
            wait_file(barrier / "ready", sw)
            # the hub listens on its own address only; each agent, on nothing, holds one TLS
            # connection from its own address to the hub's, and that is all the traffic
            assert listening(net, "hub") == {f"{hub}:{PORT}"}
            for i in range(n):
                a = f"agent-{i}"
                assert listening(net, a) == set(), a
                conns = connections(net, a)
                assert len(conns) == 1 and next(iter(conns))[1] == f"{hub}:{PORT}", (a, conns)
                assert next(iter(conns))[0].startswith(net.addr(a) + ":"), (a, conns)
            (barrier / "go").write_text("")
            (barrier / "end").write_text("")
            out = sw.wait(timeout=120)
            rcs = sw.wait_agents(timeout=10)
        except BaseException:
            print(sw.logs())
            raise
    from skycell.tools.swarm.up import run_up

    ref = run_up(s, transport="local", learn=True, progress=False)
    assert out["security"] == "mtls+acl" and out["missed_telemetry"] == 0
    assert rcs == [0] * n, sw.logs()
    want = {k: v for k, v in ref.items() if k not in WALL_CLOCK}
    assert want["steps"] == 80 and want["overhead_messages"] > 0
    assert {k: out.get(k) for k in want} == want


def fault_scenario(n: int, steps: int) -> sc.Scenario:
    """One episode of `steps` steps (at --pace 0.02: at least steps / 50 s), lease 1 s."""
    return sc.load(
        "paper-gmm",
        [
            "method=cmad", f"uavs.count={n}", f"steps={steps}", "episodes=1",
            "users.0.count=30", "users.1.count=30", f"swarm.lease_s={LEASE_S}",
            "swarm.action_deadline_s=1.0", "swarm.telemetry_deadline_s=0.5",
        ],
    )  # fmt: skip


def test_a_cut_agent_is_gone_and_rejoins_once_healed(network, tmp_path):
    n = 3
    net = network(hosts(n))
    steps = 1200  # 24 s or more: room for both cuts and a restart on a loaded machine
    with NetSwarm(fault_scenario(n, steps), net, tmp_path, hub_args=["--pace", "0.02"]) as sw:
        sw.start()
        try:
            ids = {i: sw.agent_id(i, timeout=60) for i in range(n)}
            assert ids == {i: i for i in range(n)}  # a secure agent's id is its certificate's
            sw.wait_steps(10)
            # 1. a short cut (over the lease, under the agent's grace for a vanished hub: at
            #    most CUT1_MAX_S): the agent's own session reconnects and is waited for again;
            #    the others fly on once the hub has seen agent 1 gone (a lease, then paced steps)
            t_cut1, step = time.time(), sw.steps_done
            net.cut("agent-1")
            time.sleep(LEASE_S)
            while sw.steps_done <= step + 10 and time.time() - t_cut1 < CUT1_MAX_S:
                time.sleep(0.05)
            assert sw.steps_done > step + 10, "the swarm stalled while agent 1 was cut off"
            net.heal("agent-1")
            t_heal1 = time.time()
            # 2. a long cut (4 s): agent 2 gives the hub up and exits 4; compose's
            #    `restart: on-failure` starts it again on its host, asking for its old id
            sw.wait_steps(sw.steps_done + 30)
            t_cut2 = time.time()
            net.cut("agent-2")
            rc2 = sw.agents[2].wait(timeout=LEAVE_BOUND_S)
            t_left2 = time.time()
            net.heal("agent-2")
            sw.spawn_agent(["--want-id", "2"], host="agent-2")
            assert sw.agent_id(3, timeout=60) == 2
            back = sw.steps_done
            assert back < steps - 60, "the run ended before agent 2 was back; more steps"
            out = sw.wait(timeout=60)
            rcs = sw.wait_agents(timeout=10)
        except BaseException:
            print(sw.logs())
            raise
    gone1, ready1 = events(out, "gone", 1), events(out, "ready", 1)
    assert len(gone1) == 1 and gone1[0]["t"] - t_cut1 < LEASE_S + 0.5, "cut not seen in a lease"
    assert len(ready1) == 2 and ready1[1]["t"] > t_heal1, "agent 1 never came back"
    assert sw.agents[1].returncode == 0 and not events(out, "join", 1)[0]["rejoin"]
    assert rc2 == HUB_GONE_RC and t_left2 - t_cut2 > LEASE_S + HUB_GRACE_S
    gone2, joins2 = events(out, "gone", 2), events(out, "join", 2)
    assert len(gone2) == 1 and gone2[0]["t"] - t_cut2 < LEASE_S + 0.5
    assert [e["rejoin"] for e in joins2] == [False, True]  # the same id, a new session
    assert len(events(out, "ready", 2)) == 2
    lost = events(out, "report_lost", 2)
    assert [e["session"] for e in lost] == [joins2[0]["session"]]  # the cut session's only
    # both flew again: after their return the hub waited for their actions every step, and a
    # missing one would be a missed action (or an absent one); the run went on
    assert out["steps"] == steps and "interrupted" not in out
    assert out["missed_actions"] <= 10
    # absences only between an agent's gone and its ready again, none after its return
    absent = 0
    for j in (1, 2):
        gone, ready = events(out, "gone", j), events(out, "ready", j)
        absent += ready[-1]["step"] - gone[0]["step"] + 1
    assert 0 < out["absent_actions"] <= absent, (out["absent_actions"], absent)
    assert rcs == [0, 0, HUB_GONE_RC, 0], sw.logs()


def test_cutting_the_hub_off_ends_every_agent(network, tmp_path):
    n = 3
    net = network(hosts(n))
    with NetSwarm(fault_scenario(n, 100000), net, tmp_path, hub_args=["--pace", "0.02"]) as sw:
        sw.start()
        try:
            for i in range(n):
                sw.agent_id(i, timeout=60)
            sw.wait_steps(20)
            t0 = time.monotonic()
            net.cut("hub")
            t_end = t0 + LEAVE_BOUND_S
            rcs = [a.wait(timeout=max(0.1, t_end - time.monotonic())) for a in sw.agents]
            took = time.monotonic() - t0
            left = {h: net.pids(h) for h in hosts(n)[1:]}
            assert sw.hub.poll() is None  # the hub flies on alone, every UAV hovering
            sw.hub.terminate()
            hub_rc = sw.hub.wait(timeout=15)
            out = json.loads(sw.summary_path.read_text())
        except BaseException:
            print(sw.logs())
            raise
        finally:
            still = {h: net.pids(h) for h in hosts(n)}
    assert rcs == [HUB_GONE_RC] * n, sw.logs()
    # not before the lease and the grace, not after LEAVE_BOUND_S (the waits above)
    assert LEASE_S + HUB_GRACE_S < took < LEAVE_BOUND_S, f"the agents took {took:.1f} s"
    assert left == {h: [] for h in left}, "an agent left a process behind"
    assert hub_rc == 143 and still == {h: [] for h in hosts(n)}
    assert {e["agent"] for e in events(out, "gone")} == set(range(n))
    for i in range(n):
        assert "the hub is gone; leaving" in (tmp_path / f"agent-{i}.log").read_text()
