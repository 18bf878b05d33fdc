"""An outsider with no credentials churning connections on the hub's TLS port (issue 23, item 3;
docs/ZENOH.md, "Security", connection churn), on loopback with a real hub, real agents and a
real attacker.

Zenoh 1.10.2's TLS listener pauses its accept loop for 100 ms after every failed handshake
(eclipse-zenoh/zenoh#2685), so plain TCP connects and closes at 20 a second queue every
member's handshake behind the attacker's: that residual is upstream and is measured in
docs/BENCHMARKS.md ("Connection churn"), not timed here. What the swarm does about it is
tested: each member's link waits on one connection (`TLS_OPEN_TIMEOUT_MS`) instead of giving
up at Zenoh's default 10 s and starting again at the back (against a listener that never
answers, with Zenoh's default beside it as the control), the swarm forms
and flies once the attacker's queue is served, and every socket the attacker left half-closed
on the hub's port (CLOSE-WAIT) is gone soon after it leaves.
"""

from __future__ import annotations

import os
import socket
import threading
import time

import pytest

from skycell.protocol.zenoh_bus import TLS_OPEN_TIMEOUT_MS
from skycell.tools import scenario as sc
from skycell.tools.swarm.zenoh_swarm import Swarm

N = 4
RATE = 20.0  # plain TCP connect + close per second, twice what the listener serves
HOLD = 50  # idle connections held open for the whole attack, closed at its end
ATTACK_S = 15.0  # the agents start 3 s into it
JOIN_BOUND_S = 50.0  # measured about 28 s on a loaded 2-core machine (quiet: about 5 s)
DRAIN_BOUND_S = 20.0  # the queue left behind is served at about 10 a second
CLOSE_WAIT, ESTABLISHED, SYN_SENT = "08", "01", "02"


def scenario() -> sc.Scenario:
    return sc.load(
        "paper-gmm",
        [
            "method=hover", f"uavs.count={N}", "steps=20", "episodes=1", "seed=3",
            "users.0.count=20", "users.1.count=20", "swarm.join_timeout_s=90",
        ],
    )  # fmt: skip


def tcp_rows() -> list[list[str]]:
    rows = []
    for f in ("/proc/net/tcp", "/proc/net/tcp6"):
        with open(f) as fh:
            rows += [line.split() for line in fh.readlines()[1:]]
    return rows


def port_of(addr: str) -> int:
    return int(addr.rsplit(":", 1)[1], 16)


def close_wait(port: int) -> int:
    """Sockets on the hub's side of `port` that the other end has closed and the hub not."""
    return sum(1 for r in tcp_rows() if port_of(r[1]) == port and r[3] == CLOSE_WAIT)


def socket_inodes(pid: int) -> set[str]:
    out = set()
    try:
        for fd in os.listdir(f"/proc/{pid}/fd"):
            try:
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if target.startswith("socket:["):
                out.add(target[8:-1])
    except OSError:
        pass
    return out


def links_to_hub(pid: int, port: int) -> set[int]:
    """Local ports of the connections process `pid` holds to the hub's `port`."""
    inodes = socket_inodes(pid)
    return {
        port_of(r[1])
        for r in tcp_rows()
        if port_of(r[2]) == port and r[3] in (ESTABLISHED, SYN_SENT) and r[9] in inodes
    }


class Attacker(threading.Thread):
    """No credentials: holds `hold` idle connections and connects + closes `rate` times a
    second for `seconds`, then closes everything it holds."""

    def __init__(self, port: int, rate: float, hold: int, seconds: float):
        super().__init__(daemon=True)
        self.port, self.rate, self.hold, self.seconds = port, rate, hold, seconds
        self.churned = 0
        self.held = 0

    def run(self) -> None:
        held = []
        for _ in range(self.hold):
            s = socket.socket()
            try:
                s.connect(("127.0.0.1", self.port))
                held.append(s)
            except OSError:
                s.close()
        self.held = len(held)
        t0 = time.monotonic()
        while time.monotonic() - t0 < self.seconds:
            s = socket.socket()
            s.settimeout(1.0)
            try:
                s.connect(("127.0.0.1", self.port))
            except OSError:
                pass
            s.close()
            self.churned += 1
            time.sleep(max(0.0, t0 + self.churned / self.rate - time.monotonic()))
        for s in held:
            s.close()


def wait_port(port: int, timeout: float = 30.0) -> None:
    t_end = time.monotonic() + timeout
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), 0.2).close()
            return
        except OSError:
            if time.monotonic() > t_end:
                raise
            time.sleep(0.05)


@pytest.mark.slow
def test_the_swarm_forms_through_connection_churn_and_the_hub_drops_what_it_left(tmp_path):
    assert TLS_OPEN_TIMEOUT_MS > ATTACK_S * 1000  # a link attempt outlasts the attack's queue
    with Swarm(scenario(), workdir=tmp_path / "swarm") as sw:
        sw.start_hub()
        wait_port(sw.port)
        sw.start_forkserver()
        time.sleep(1.0)
        attacker = Attacker(sw.port, RATE, HOLD, ATTACK_S)
        attacker.start()
        time.sleep(3.0)
        t0 = time.monotonic()
        for _ in range(N):
            sw.spawn_agent()
        joined: dict[int, float] = {}
        links: dict[int, set[int]] = {i: set() for i in range(N)}
        peak_close_wait = 0
        while len(joined) < N and time.monotonic() - t0 < JOIN_BOUND_S:
            for i, p in enumerate(sw.agents):
                if i not in joined:
                    links[i] |= links_to_hub(p.pid, sw.port)
                    f = sw.dir / f"agent-{i}.id"
                    if f.is_file() and f.read_text().strip():
                        joined[i] = time.monotonic() - t0
            peak_close_wait = max(peak_close_wait, close_wait(sw.port))
            time.sleep(0.05)
        logs = sw.logs()
        assert attacker.held == HOLD and attacker.churned >= RATE * ATTACK_S * 0.8
        assert peak_close_wait > 20, "the attack did not queue anything: it tests nothing"
        # the swarm forms, every agent within the bound
        assert len(joined) == N, f"joined {sorted(joined)} within {JOIN_BOUND_S} s\n{logs}\n{links}"
        # How many connections each agent used is not asserted here: the hub's listener also
        # drops a handshake it has not finished in 10 s (Zenoh's tls_handshake_timeout_ms),
        # which a loaded machine reaches while the attacker's queue is served (CI did: 3 each).
        # That the agent's own side waits is tested below against a listener that never answers.
        attacker.join(timeout=ATTACK_S + 5)
        t_left = time.monotonic()
        while close_wait(sw.port) and time.monotonic() - t_left < DRAIN_BOUND_S:
            time.sleep(0.2)
        assert close_wait(sw.port) == 0, f"{close_wait(sw.port)} sockets left in CLOSE-WAIT"
        out = sw.wait(timeout=60)
        assert sw.hub_rc == 0, sw.logs()
        assert out["security"] == "mtls+acl" and out["joins"] == N and out["steps"] == 20


class SilentListener(threading.Thread):
    """Accepts TCP connections and never says a word: a TLS handshake that never ends, as a
    member's link sees the hub's while the hub's accept loop is queued behind an attacker."""

    def __init__(self):
        super().__init__(daemon=True)
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.sock.settimeout(0.2)
        self.port = self.sock.getsockname()[1]
        self.accepted: list[float] = []
        self.stop = threading.Event()

    def run(self) -> None:
        held = []
        while not self.stop.is_set():
            try:
                conn, _ = self.sock.accept()
            except TimeoutError:
                continue
            self.accepted.append(time.monotonic())
            held.append(conn)
        for c in held:
            c.close()
        self.sock.close()


@pytest.mark.slow
def test_a_member_waits_on_one_link_where_zenoh_would_start_again_at_10_s(tmp_path):
    """The agent's own session configuration (protocol/security + zenoh_bus, as
    agent/process.py builds it) against a listener that never answers: one connection held
    for longer than Zenoh's default open_timeout (10 s), where that default opens a second."""
    import zenoh

    from skycell.protocol import keys as K
    from skycell.protocol.security import Credentials, session_security
    from skycell.protocol.zenoh_bus import zenoh_config
    from skycell.tools.swarm.credentials import init

    d = init(tmp_path / "credentials", 1, days=1)
    creds = Credentials.load(d / "ca.pem", d / "agent-0.pem", d / "agent-0.key")
    wait_s = 12.5  # past 10 s; both sessions run side by side, each to its own listener
    runs = {}
    sessions = []
    for name, open_timeout in (("ours", None), ("zenoh's default", 10_000)):
        srv = SilentListener()
        srv.start()
        cfg = zenoh_config(
            "peer", [], [f"tls/127.0.0.1:{srv.port}"], lease_s=1.0,
            security=session_security(creds, K.Keys("sc"), 1, router=False),
        )  # fmt: skip
        if open_timeout is not None:
            cfg.insert_json5("transport/unicast/open_timeout", str(open_timeout))
        t0 = time.monotonic()
        sessions.append(zenoh.open(cfg))
        runs[name] = (srv, t0)
    time.sleep(wait_s)
    got = {}
    for name, (srv, t0) in runs.items():  # the listeners go first: a session in the middle
        srv.stop.set()  # of opening a link does not close in time
        srv.join(timeout=5)
        got[name] = [round(t - t0, 1) for t in srv.accepted]
    for s in sessions:
        s.close()
    assert TLS_OPEN_TIMEOUT_MS > wait_s * 1000
    assert len(got["ours"]) == 1, got  # waited on its one connection
    # the control: the same session with Zenoh's 10 s gave that connection up and opened another
    assert len(got["zenoh's default"]) >= 2 and got["zenoh's default"][1] >= 9.5, got


# ---- the benchmark (docs/BENCHMARKS.md, "Connection churn"): not a test ---------------------
def _swarm_join_s(attack: bool) -> list[float]:
    """Seconds from spawn until each of the N real agents is ready, quiet or under the attack
    of the test."""
    import tempfile

    with Swarm(scenario(), workdir=tempfile.mkdtemp(prefix="skycell-churn-")) as sw:
        sw.start_hub()
        wait_port(sw.port)
        sw.start_forkserver()
        time.sleep(1.0)
        if attack:
            Attacker(sw.port, RATE, HOLD, ATTACK_S).start()
            time.sleep(3.0)
        t0 = time.monotonic()
        for _ in range(N):
            sw.spawn_agent()
        joined: dict[int, float] = {}
        while len(joined) < N and time.monotonic() - t0 < 90:
            for i in range(N):
                f = sw.dir / f"agent-{i}.id"
                if i not in joined and f.is_file() and f.read_text().strip():
                    joined[i] = round(time.monotonic() - t0, 1)
            time.sleep(0.05)
        sw.terminate()
        return sorted(joined.values())


def _member_link_s(open_timeout_ms: int, seconds: float = 20.0, start_s: float = 5.0) -> float:
    """Seconds until a session holding agent-0's certificate has its link to the hub, started
    `start_s` into `seconds` of churn at RATE, with `open_timeout_ms`."""
    import json
    import tempfile

    from skycell.protocol.zenoh_bus import zenoh_config

    with Swarm(scenario(), workdir=tempfile.mkdtemp(prefix="skycell-churn-")) as sw:
        sw.start_hub()
        wait_port(sw.port)
        Attacker(sw.port, RATE, 0, seconds).start()
        time.sleep(start_s)
        cfg = zenoh_config("peer", [], [sw.endpoint], lease_s=1.0)
        d = sw.credentials
        key, cert = str(d / "agent-0.key"), str(d / "agent-0.pem")
        tls = {"root_ca_certificate": str(d / "ca.pem"), "enable_mtls": True,
               "verify_name_on_connect": False, "connect_private_key": key,
               "connect_certificate": cert, "listen_private_key": key,
               "listen_certificate": cert}  # fmt: skip
        cfg.insert_json5("transport/link/tls", json.dumps(tls))
        cfg.insert_json5("transport/unicast/open_timeout", str(open_timeout_ms))
        import zenoh

        t0 = time.monotonic()
        s = zenoh.open(cfg)
        while not list(s.info.peers_zid()) and time.monotonic() - t0 < 90:
            time.sleep(0.01)
        dt = time.monotonic() - t0
        s.close()
        sw.terminate()
        return round(dt, 1)


if __name__ == "__main__":  # python tests/test_tls_accept_flood.py
    quiet, churn = _swarm_join_s(False), _swarm_join_s(True)
    zenoh_default, ours = _member_link_s(10_000), _member_link_s(TLS_OPEN_TIMEOUT_MS)
    print(f"| {N} agents join, quiet | {quiet[-1]} s (all: {quiet}) |")
    print(f"| {N} agents join, {RATE:g}/s churn for {ATTACK_S:g} s + {HOLD} idle | "
          f"{churn[-1]} s (all: {churn}) |")  # fmt: skip
    print(
        f"| a member's link, {RATE:g}/s churn for 20 s, from 5 s in: open_timeout 10 s "
        f"(Zenoh's) / {TLS_OPEN_TIMEOUT_MS // 1000} s (ours) | {zenoh_default} s / {ours} s |"
    )
