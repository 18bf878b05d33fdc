"""The `skycell hub` / `skycell agent` fronts (tools/swarm/processes.py): flags that would be
dropped are refused, the Welcome carries what an agent needs without the world's physics, and
the processes of a real swarm carry readable titles in `ps`."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from skycell.agent.config import AgentConfig
from skycell.protocol.codec import decode, encode
from skycell.protocol.config import ConfigError, from_mapping
from skycell.protocol.messages import Welcome
from skycell.tools import scenario as sc
from skycell.tools.cli import COMMANDS, build_parser, main
from skycell.tools.swarm.processes import hub_scenario, welcome_mapping


@pytest.mark.parametrize(
    ("flag", "value"),
    [
        ("--agents", "3"),
        ("--method", "cmad"),
        ("--episodes", "2"),
        ("--steps", "5"),
        ("--seed", "4"),
        ("--scenario", "paper-rw"),
    ],
)
def test_hub_scenario_json_refuses_flags_it_would_drop(tmp_path, capsys, flag, value):
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(sc.load("paper-gmm").to_dict()))
    rc = main(["hub", "--scenario-json", str(path), flag, value])
    err = capsys.readouterr().err
    assert rc == 2
    assert flag in err and "--scenario-json" in err, err


def test_hub_scenario_json_alone_and_with_set(tmp_path):
    base = sc.load("paper-gmm", ["uavs.count=3", "method=cmad"])
    path = tmp_path / "scenario.json"
    path.write_text(json.dumps(base.to_dict()))
    args = build_parser().parse_args(["hub", "--scenario-json", str(path)])
    assert hub_scenario(args) == base
    args = build_parser().parse_args(["hub", "--scenario-json", str(path), "--set", "steps=7"])
    got = hub_scenario(args)
    assert got.world.steps == 7 and got.world.uavs.count == 3 and got.method == "cmad"


def test_hub_flags_without_scenario_json_keep_their_defaults():
    args = build_parser().parse_args(["hub", "--steps", "9"])
    s = hub_scenario(args)
    assert (s.name, s.world.uavs.count, s.method, s.episodes, s.world.steps) == (
        "paper-gmm",
        8,
        "random",
        1,
        9,
    )
    args = build_parser().parse_args(["hub", "--agents", "3", "--method", "mad"])
    s = hub_scenario(args)
    assert (s.world.uavs.count, s.method) == (3, "mad")


def test_welcome_carries_the_agent_config_whole():
    """The agent builds its config from the Welcome with from_mapping alone (no derive, so no
    physics): after the codec's round trip it equals the scenario's, derived fields included."""
    s = sc.load("paper-gmm", ["method=cmad", "episodes=3"])
    mapping = {**welcome_mapping(s), "world_model": s.world.model_fingerprint()}
    w = Welcome(session="abc", agent=1, n_agents=8, seed=s.seed, method="cmad", scenario=mapping)
    back = decode(encode(w))
    assert from_mapping(AgentConfig, back.scenario["agent"]) == s.agent
    assert back.scenario["agent"]["state"]["e_ref"] == s.agent.state.e_ref > 0
    assert back.scenario["world_model"] == s.world.model_fingerprint()
    # without the hub's "world_model", the scenario's own mapping: it loads back to the same
    # scenario (the derived values it carries are the ones its world implies)
    rest = {k: v for k, v in back.scenario.items() if k != "world_model"}
    assert sc.load(data=rest) == s
    with pytest.raises(ConfigError, match="agent.state.nope"):
        from_mapping(AgentConfig, {"state": {"nope": 1}}, "agent")


def test_one_registry_lists_every_subcommand():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    assert list(sub.choices) == list(COMMANDS)


def _children() -> dict[int, list[int]]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rpartition(")")[2].split()[1])
        kids.setdefault(ppid, []).append(int(d.name))
    return kids


def _descendants(pid: int) -> list[int]:
    kids, out, todo = _children(), [], [pid]
    while todo:
        p = todo.pop()
        for c in kids.get(p, []):
            out.append(c)
            todo.append(c)
    return out


def _title(pid: int) -> str:
    try:
        raw = (Path("/proc") / str(pid) / "cmdline").read_bytes()
    except OSError:
        return ""
    return " ".join(raw.replace(b"\0", b" ").decode("utf-8", "replace").split())


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="needs Linux /proc")
def test_real_swarm_processes_have_readable_titles(tmp_path):
    """`skycell up --agents 2` over Zenoh: its hub reads `skycell hub` and its agents
    `skycell agent 0` and `skycell agent 1` in /proc/<pid>/cmdline (what ps shows)."""
    exe = shutil.which("skycell", path=str(Path(sys.executable).parent)) or "skycell"
    cmd = [exe, "up", "--agents", "2", "--method", "cmad", "--steps", "1500", "--no-log"]
    cmd += ["--quiet", "--summary-json", str(tmp_path / "s.json")]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=tmp_path)
    want = {"skycell hub", "skycell agent 0", "skycell agent 1"}
    seen: set[str] = set()
    try:
        t_end = time.monotonic() + 90
        while proc.poll() is None and time.monotonic() < t_end and not want <= seen:
            seen |= {_title(p) for p in _descendants(proc.pid)}
            time.sleep(0.05)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert want <= seen, (seen, err.decode()[-2000:])
    assert proc.returncode == 0, err.decode()[-2000:]
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["agents"] == 2 and summary["transport"] == "zenoh"
