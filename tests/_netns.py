"""A small network of Linux network namespaces for tests: every host its own namespace with
its own address on one switch, and a way to pull one host's cable and plug it back in.

    with Network(["hub", "agent-0", "agent-1"]) as net:
        net.addr("hub")                        # "10.77.0.1"
        subprocess.Popen(net.cmd("hub", ["skycell", "hub", ...]))
        net.cut("agent-0"); ...; net.heal("agent-0")

Layout: a namespace per host (``skyns-<pid>-<n>-<host>``) with one interface, ``eth0``,
10.77.0.(i+1)/24 in the order the hosts are given, and ``lo`` up; one more namespace,
``skyns-<pid>-<n>-switch``, holds a Linux bridge and the other end of every host's veth pair
(``p<i>``). Nothing is made in the namespace the tests run in: no interface, no route, no
address, so parallel runs cannot collide (each has its own switch, and the same addresses in
other namespaces are other hosts) and deleting the namespaces deletes everything.

`cut` sets the host's switch port down: the host keeps its address and its route, its packets
go nowhere and nothing reaches it, as when a cable is pulled or a link in between fails; TCP
notices only by its timeouts, Zenoh by its lease. `heal` sets the port up again.

Clean-up is guaranteed as far as a process can guarantee it: `close` (the context manager, an
atexit hook) kills every process still inside the namespaces (they are this test's: it made
the namespaces) and deletes them; a run that was SIGKILLed leaves namespaces named after a pid
that is gone, and the next `Network` deletes those first (`clean_leftovers`).
"""

from __future__ import annotations

import atexit
import itertools
import os
import re
import shutil
import signal
import subprocess
from collections.abc import Sequence

PREFIX = "skyns"
SUBNET = "10.77.0"
_NAME = re.compile(rf"{PREFIX}-(\d+)-\d+-[\w.-]+")
_count = itertools.count()


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    res = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20)
    if check and res.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {res.stderr.strip() or res.returncode}")
    return res


class NetnsError(RuntimeError):
    """An `ip` command failed (its command line and stderr)."""


HOSTS_TEST_ENV = "SKYCELL_HOSTS_TEST"
# the hosts tests (this module's users: tests/test_netns.py, tests/test_experiment_ray.py) are
# a CI step of their own, as the compose test is, so that `make test` stays short: they build
# hosts of their own and run about 5 minutes on 2 cores (5 min 20 s from a fresh clone)
NOT_SELECTED = f"hosts test: set {HOSTS_TEST_ENV}=1 (make hosts-test) to run it"


def selected() -> bool:
    return os.environ.get(HOSTS_TEST_ENV) == "1"


def unavailable() -> str | None:
    """Why namespaces cannot be made here (not root, no `ip`, the kernel refuses), or None.
    Tries for real: makes a namespace with a veth pair and a bridge, then deletes it."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on PATH"
    if os.geteuid() != 0:
        return f"network namespaces need root (euid {os.geteuid()})"
    probe = f"{PREFIX}-{os.getpid()}-{next(_count)}-probe"
    try:
        _ip("netns", "add", probe)
        _ip("-n", probe, "link", "add", "br0", "type", "bridge")
        _ip("-n", probe, "link", "add", "v0", "type", "veth", "peer", "name", "v1")
    except (NetnsError, OSError, subprocess.SubprocessError) as exc:
        return f"cannot make network namespaces here: {exc}"
    finally:
        _ip("netns", "del", probe, check=False)
    return None


def namespaces() -> list[str]:
    """Names of the namespaces `ip netns` knows."""
    out = _ip("netns", "list", check=False).stdout
    return [line.split()[0] for line in out.splitlines() if line.strip()]


def _kill_inside(ns: str) -> None:
    pids = _ip("netns", "pids", ns, check=False).stdout.split()
    for pid in pids:
        try:
            os.kill(int(pid), signal.SIGKILL)
        except (ProcessLookupError, ValueError):
            pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_leftovers() -> list[str]:
    """Deletes the namespaces of earlier runs whose process is gone (a crashed or SIGKILLed
    test), and whatever still runs inside them; returns their names. A live run's namespaces
    are left alone."""
    gone = []
    for ns in namespaces():
        m = _NAME.fullmatch(ns)
        if m and not _alive(int(m.group(1))):
            _kill_inside(ns)
            _ip("netns", "del", ns, check=False)
            gone.append(ns)
    return gone


class Network:
    """Hosts on one switch, each in its own network namespace (see the module docstring)."""

    def __init__(self, hosts: Sequence[str], subnet: str = SUBNET):
        if len(set(hosts)) != len(hosts) or not hosts or len(hosts) > 250:
            raise ValueError(f"hosts must be 1 to 250 distinct names, got {list(hosts)}")
        for h in hosts:
            if not re.fullmatch(r"[\w.-]+", h) or h == "switch":
                raise ValueError(f"host name {h!r}: letters, digits, '_', '.', '-'; not 'switch'")
        self.hosts = list(hosts)
        self.subnet = subnet
        self.tag = f"{PREFIX}-{os.getpid()}-{next(_count)}"
        self.switch = f"{self.tag}-switch"
        self.made: list[str] = []
        self._closed = False
        self.cleaned = clean_leftovers()
        atexit.register(self.close)
        try:
            self._make()
        except BaseException:
            self.close()
            raise

    def ns(self, host: str) -> str:
        """The namespace of `host`."""
        if host not in self.hosts:
            raise KeyError(f"no host {host!r}; hosts: {self.hosts}")
        return f"{self.tag}-{host}"

    def addr(self, host: str) -> str:
        return f"{self.subnet}.{self.hosts.index(host) + 1}"

    def port(self, host: str) -> str:
        """The switch's port of `host` (an interface in the switch's namespace)."""
        return f"p{self.hosts.index(host)}"

    def _make(self) -> None:
        _ip("netns", "add", self.switch)
        self.made.append(self.switch)
        sw = self.switch
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for h in self.hosts:
            ns = self.ns(h)
            _ip("netns", "add", ns)
            self.made.append(ns)
            p = self.port(h)
            _ip("link", "add", "eth0", "netns", ns, "type", "veth", "peer", "name", p, "netns", sw)
            _ip("-n", sw, "link", "set", p, "master", "br0", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(h)}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")

    def cmd(self, host: str, argv: Sequence[str]) -> list[str]:
        """`argv` run on `host` (`ip netns exec` execs it: the pid is the command's own)."""
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def cut(self, host: str) -> None:
        """Pull `host`'s cable: its switch port goes down."""
        _ip("-n", self.switch, "link", "set", self.port(host), "down")

    def heal(self, host: str) -> None:
        _ip("-n", self.switch, "link", "set", self.port(host), "up")

    def pids(self, host: str) -> list[int]:
        """Processes running on `host` now."""
        return [int(p) for p in _ip("netns", "pids", self.ns(host), check=False).stdout.split()]

    def close(self) -> None:
        """Kills what still runs on the hosts and deletes every namespace (the switch's with
        the bridge and the veth pairs in it). Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        for ns in self.made:
            _kill_inside(ns)
        for ns in reversed(self.made):
            _ip("netns", "del", ns, check=False)
        atexit.unregister(self.close)

    def __enter__(self) -> Network:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
