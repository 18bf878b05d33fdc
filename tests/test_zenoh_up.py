"""`skycell up` (Zenoh) leaves no process behind, after a normal end, after Ctrl-C and after
one of its agents crashed; compose.yaml parses, its commands exist in the CLI, and its topology
(router-mode hub, client agents connected only to it) runs natively."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import yaml

from skycell.tools import scenario as sc
from skycell.tools.cli import build_parser
from skycell.tools.summary import UP_SUMMARY_KEYS
from skycell.tools.swarm.credentials import init
from skycell.tools.swarm.zenoh_swarm import Swarm

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[1]
SMALL = ["--set", "users.0.count=30", "--set", "users.1.count=30"]


def tagged(tag: str) -> list[int]:
    """Pids of live processes whose environment carries `tag`."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            env = (d / "environ").read_bytes()
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if f"SKYCELL_TEST_TAG={tag}".encode() in env and state != "Z":
            out.append(int(d.name))
    return out


def up(tag: str, args: list[str], tmp: Path) -> subprocess.Popen:
    """`skycell up` run from `tmp`, so its default recording (runs/<time>/run.mcap) lands
    there and not in the checkout."""
    env = dict(os.environ, SKYCELL_TEST_TAG=tag)
    return subprocess.Popen(
        [sys.executable, "-m", "skycell.tools.cli", "up", "--quiet", *SMALL, *args,
         "--summary-json", str(tmp / "summary.json")],
        env=env, cwd=tmp, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip


def wait_gone(tag: str, timeout: float = 10.0) -> list[int]:
    t_end = time.monotonic() + timeout
    while (left := tagged(tag)) and time.monotonic() < t_end:
        time.sleep(0.1)
    return left


def wait_count(tag: str, n: int, timeout: float = 60.0) -> list[int]:
    t_end = time.monotonic() + timeout
    while len(pids := tagged(tag)) < n:
        assert time.monotonic() < t_end, f"only {len(pids)} of {n} processes started"
        time.sleep(0.1)
    return pids


def test_up_finishes_and_leaves_nothing(tmp_path):
    tag = uuid.uuid4().hex
    p = up(
        tag,
        ["--agents", "3", "--method", "cmad", "--steps", "20", "--log", str(tmp_path / "run.mcap")],
        tmp_path,
    )
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 0, out
    s = json.loads((tmp_path / "summary.json").read_text())
    for key in UP_SUMMARY_KEYS:
        assert key in s, key
    assert s["steps"] == 20 and s["agents"] == 3 and s["transport"] == "zenoh"
    assert (tmp_path / "run.mcap").stat().st_size > 0
    assert wait_gone(tag, 5.0) == []


def test_up_ctrl_c_leaves_nothing(tmp_path):
    tag = uuid.uuid4().hex
    p = up(tag, ["--agents", "3", "--method", "random", "--steps", "100000"], tmp_path)
    # up, hub, fork server, 3 agents
    wait_count(tag, 6)
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    p.communicate(timeout=30)
    assert p.returncode == 130
    assert wait_gone(tag, 10.0) == []


def test_up_survives_a_crashed_agent_and_leaves_nothing(tmp_path):
    tag = uuid.uuid4().hex
    p = up(
        tag,
        [
            "--agents",
            "3",
            "--method",
            "cmad",
            "--steps",
            "150",
            "--set",
            "swarm.action_deadline_s=0.5",
        ],
        tmp_path,
    )

    # the agents are the fork server's children (up, hub, its recording's writer, the fork
    # server and 3 agents: 7 processes, and 6 may be there before the third agent is)
    def ppid(pid: int) -> int:
        try:
            return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])
        except OSError:
            return -1

    t_end = time.monotonic() + 60
    while True:
        pids = wait_count(tag, 6)
        parents = {pid: ppid(pid) for pid in pids}
        agents = [pid for pid, pp in parents.items() if list(parents.values()).count(pp) == 3]
        if len(agents) == 3:
            break
        assert time.monotonic() < t_end, f"no fork server with 3 agents among {parents}"
        time.sleep(0.05)

    # wait until all three are ready (the swarm's folder holds the hub's stderr, hub.log; its
    # command line reads only "skycell hub", its process title, once the hub has set it: the
    # agents may be up before, so it is polled for)
    def titled(pid: int) -> bool:
        try:
            return b"skycell hub" in Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            return False

    t_end = time.monotonic() + 60
    while not (hubs := [pid for pid in tagged(tag) if titled(pid)]):
        assert time.monotonic() < t_end, "no process titled 'skycell hub'"
        time.sleep(0.05)
    hub = hubs[0]
    workdir = Path(os.readlink(f"/proc/{hub}/fd/2")).parent
    t_end = time.monotonic() + 60
    while len(list(workdir.glob("agent-*.id"))) < 3:
        assert time.monotonic() < t_end, "agents never became ready"
        time.sleep(0.05)
    os.kill(agents[0], signal.SIGKILL)
    out, _ = p.communicate(timeout=120)
    assert p.returncode == 0, out
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["steps"] == 150
    assert wait_gone(tag, 5.0) == []


# ---- compose ----------------------------------------------------------------------------------
_VAR = re.compile(r"\$\{(\w+):-([^}]*)\}")


def compose_commands() -> dict[str, list[str]]:
    data = yaml.safe_load((ROOT / "compose.yaml").read_text())
    return {
        name: [_VAR.sub(lambda m: m.group(2), str(a)) for a in svc["command"]]
        for name, svc in data["services"].items()
    }


def test_compose_parses_and_its_commands_exist(tmp_path):
    data = yaml.safe_load((ROOT / "compose.yaml").read_text())
    agents = [f"agent-{j}" for j in range(8)]
    assert set(data["services"]) == {"hub", *agents}
    assert "runs" in data["volumes"]
    for svc in data["services"].values():
        assert "healthcheck" in svc and svc.get("stop_signal") == "SIGTERM"
    parser = build_parser()
    cmds = compose_commands()
    hub = parser.parse_args(cmds["hub"])
    assert hub.command == "hub" and hub.mode == "router" and not hub.insecure
    port = hub.listen[0].rsplit(":", 1)[1]
    assert hub.listen[0].startswith("tls/")
    # every secret is a file `skycell credentials init` writes; each container gets its own
    creds = init(tmp_path / "credentials", 8)
    files = {name: _VAR.sub(lambda m: str(creds), s["file"]) for name, s in data["secrets"].items()}
    assert all(Path(f).is_file() for f in files.values()), files

    def mounted(svc: str) -> dict[str, str]:  # /run/secrets/<target> -> the file on the host
        return {
            f"/run/secrets/{m['target']}": Path(files[m["source"]]).name
            for m in data["services"][svc]["secrets"]
        }

    assert mounted("hub") == {
        hub.ca: "ca.pem",
        hub.cert: "hub.pem",
        hub.key: "hub.key",
    }
    for j, name in enumerate(agents):
        agent = parser.parse_args(cmds[name])
        assert agent.command == "agent" and agent.mode == "client" and not agent.insecure
        assert agent.connect == [f"tls/hub:{port}"] and agent.listen == ["none"]
        assert mounted(name) == {
            agent.ca: "ca.pem",
            agent.cert: f"agent-{j}.pem",
            agent.key: f"agent-{j}.key",
        }
        assert data["services"][name]["depends_on"]["hub"]["condition"] == "service_healthy"
    assert "credentials" in (ROOT / ".dockerignore").read_text().split()
    docker = (ROOT / "Dockerfile").read_text()
    assert "torch==2.13.0" in docker and "download.pytorch.org/whl/cpu" in docker
    assert 'ENTRYPOINT ["skycell"]' in docker


def test_compose_topology_runs_natively(tmp_path):
    """The router-mode hub on its own endpoint, the agents in client mode connected only to
    it (no listening sockets of their own): telemetry is routed by the hub's Zenoh router."""
    s = sc.load(
        "paper-gmm",
        [
            "method=cmad",
            "uavs.count=3",
            "steps=20",
            "episodes=1",
            "users.0.count=30",
            "users.1.count=30",
            "swarm.action_deadline_s=20.0",
            "swarm.telemetry_deadline_s=10.0",
        ],
    )
    with Swarm(s, workdir=tmp_path, mode="client") as sw:
        cmd = sw.agent_cmd()
        assert cmd[cmd.index("--mode") + 1] == "client"
        sw.start()
        out = sw.wait(timeout=120)
    from skycell.tools.swarm.local_swarm import run_local

    ref = run_local(s)
    assert out["steps"] == 20 and out["missed_telemetry"] == 0
    assert out["overhead_payload_bits"] == ref.ledger.totals()["payload_bits"]
