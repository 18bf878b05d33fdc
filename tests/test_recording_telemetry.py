"""The telemetry of a recorded run, over either transport (real processes, real Zenoh
sessions on loopback, real files): `skycell overhead` of the recording gives the run summary's
figures, the Zenoh and in-process recordings of one seed give the same bits per UAV per step,
and a killed agent's lost report is said, not silently missing, with what it had reported kept.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import msgpack
import pytest

from skycell.tools import scenario as sc
from skycell.tools.recording.mcap_read import open_recording
from skycell.tools.recording.overhead import format_report, report
from skycell.tools.swarm.up import run_up
from skycell.tools.swarm.zenoh_swarm import Swarm

pytestmark = pytest.mark.slow
SMALL = ["users.0.count=30", "users.1.count=30"]
SLACK = ["swarm.action_deadline_s=20.0", "swarm.telemetry_deadline_s=10.0"]
ENV = {**os.environ, "TQDM_DISABLE": "1"}


def cli(args: list[str], cwd: Path) -> str:
    p = subprocess.run(
        [sys.executable, "-m", "skycell.tools.cli", *args],
        cwd=cwd, env=ENV, capture_output=True, text=True, timeout=180,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    return p.stdout


def sent_rows(path: Path) -> dict[tuple[int, int, int], list[tuple[int, int, int]]]:
    """(episode, step, sender) -> sorted [(receiver, payload bytes, wire bytes)], every
    /telemetry record of that step added up."""
    out: dict[tuple[int, int, int], list] = defaultdict(list)
    for _, m in open_recording(path).decoded(["/telemetry"]):
        for s, r, p, w in m["links"]:
            out[(m["episode"], m["step"], s)].append((r, p, w))
    return {k: sorted(v) for k, v in out.items()}


def publish_times(path: Path) -> tuple[dict, list]:
    """The publish time of each world record by (episode, step), and each /telemetry
    record's (episode, step, publish time)."""
    worlds, tel = {}, []
    for m in open_recording(path).messages(["/world", "/telemetry"]):
        d = msgpack.unpackb(m.data, raw=False)
        if m.topic == "/world":
            worlds[(d["episode"], d["step"])] = m.publish_time
        else:
            tel.append((d["episode"], d["step"], m.publish_time))
    return worlds, tel


@pytest.mark.parametrize("method,agents,episodes,steps", [("cmad", 4, 2, 25), ("maddpg", 3, 1, 12)])
def test_overhead_of_the_recording_is_the_summary_on_both_transports(
    tmp_path, method, agents, episodes, steps
):
    args = [
        "up", "--quiet", "--agents", str(agents), "--method", method, "--episodes",
        str(episodes), "--steps", str(steps), "--seed", "3",
    ]  # fmt: skip
    for kv in SMALL + SLACK:
        args += ["--set", kv]
    got = {}
    for transport in ("local", "zenoh"):
        log, summ = tmp_path / f"{transport}.mcap", tmp_path / f"{transport}.json"
        cli([*args, "--transport", transport, "--log", str(log), "--summary-json", str(summ)],
            tmp_path)  # fmt: skip
        s = json.loads(summ.read_text())
        text = cli(["overhead", str(log), "--json", "--per-step"], tmp_path)
        oh = json.loads(text)
        assert s["transport"] == transport and s["missed_actions"] == 0
        assert s["missed_telemetry"] == 0
        assert s["overhead_payload_bits"] > 0
        # the pre-stop hook's check: the summary's integer is in the report's text
        assert str(s["overhead_payload_bits"]) in text
        for key in ("overhead_payload_bits", "overhead_wire_bits", "overhead_messages"):
            assert oh[key] == s[key], (transport, key)
        assert oh["overhead_bits_per_uav_step"] == pytest.approx(s["overhead_bits_per_uav_step"])
        assert oh["steps"] == episodes * (steps + 1)
        assert oh["complete"] and oh["report_problems"] == []
        # every /telemetry record carries its own step's sim time, late ones too
        worlds, tel = publish_times(log)
        assert tel and all(worlds[(e, st)] == t for e, st, t in tel), transport
        got[transport] = (oh, sent_rows(log))
    (oh_l, rows_l), (oh_z, rows_z) = got["local"], got["zenoh"]
    assert oh_z["per_uav"] == oh_l["per_uav"]
    assert oh_z["per_step"] == oh_l["per_step"]  # payload and wire bits per UAV per step
    assert rows_z == rows_l  # message by message
    for key in ("overhead_payload_bits", "overhead_wire_bits", "peak_payload_bits_per_uav_step"):
        assert oh_z[key] == oh_l[key], key


def scenario(steps: int) -> sc.Scenario:
    return sc.load(
        "paper-gmm",
        [
            "method=cmad", "uavs.count=4", f"steps={steps}", "episodes=1", "seed=5", *SMALL,
            "swarm.lease_s=1.0", "swarm.action_deadline_s=5.0",
            "swarm.telemetry_deadline_s=2.0",
        ],
    )  # fmt: skip


def hub_step(sw: Swarm, path: Path) -> int:
    """Steps the hub has done, from its progress lines on stdout."""
    line = sw.hub.stdout.readline()
    assert line, (sw.hub.poll(), sw.logs())
    return int(line.split()[2]) if line.startswith("@progress ") else -1


def test_a_killed_agents_lost_report_is_recorded_and_what_it_reported_is_kept(tmp_path):
    s = scenario(70)
    log = tmp_path / "run.mcap"
    with Swarm(s, workdir=tmp_path / "w", log=str(log), progress=True,
               hub_args=["--pace", "0.03"]) as sw:  # fmt: skip
        sw.start()
        while hub_step(sw, log) < 32:
            pass
        ids = {i: sw.agent_id(i) for i in range(4)}
        sw.agents[next(i for i, j in ids.items() if j == 1)].kill()
        for _ in sw.hub.stdout:  # the rest of the run
            pass
        out = sw.wait(timeout=90)
    assert out["steps"] == 70 and out["absent_actions"] > 0
    lost = out["reports_lost"]
    assert [e["agent"] for e in lost] == [1]
    through = lost[0]["reported_through"]
    assert 19 <= through[1] < 70  # a batch every 20 steps: at least steps 0..19 reported
    # the recording says so, and `skycell overhead` of it too
    events = [m for _, m in open_recording(log).decoded(["/events"]) if m["kind"] == "report_lost"]
    assert len(events) == 1 and events[0]["agent"] == 1
    assert events[0]["reported_through"] == through
    oh = report(log)
    assert not oh["complete"] and [p["agent"] for p in oh["report_problems"]] == [1]
    assert f"INCOMPLETE: agent 1 (session {lost[0]['session']})" in format_report(oh)
    assert oh["overhead_payload_bits"] == out["overhead_payload_bits"]
    assert oh["overhead_wire_bits"] == out["overhead_wire_bits"]
    # what agent 1 reported before it died is all there, exactly what it sent (the same
    # steps in process), and nothing of it after what it reported
    rows = sent_rows(log)
    mine = {k: v for k, v in rows.items() if k[2] == 1}
    assert sum(map(len, mine.values())) == lost[0]["recorded_messages"] > 0
    assert max(st for _e, st, _s in mine) <= through[1]
    local_log = tmp_path / "local.mcap"
    run_up(scenario(70), transport="local", progress=False, log=str(local_log))
    ref = {k: v for k, v in sent_rows(local_log).items() if k[2] == 1 and k[1] <= through[1]}
    assert mine == ref


def test_a_stopped_hub_records_the_agents_last_rows(tmp_path):
    """SIGTERM to the hub mid-run: it tells the agents End, takes their final reports for up
    to a second and closes the file: the telemetry of every recorded step is in it, exactly
    what the in-process swarm sends over those steps, and nothing is said lost. (Zenoh may
    hand an agent End before the last step's observation, on another key: the agent then
    ignores that observation and sends nothing for it.)"""
    s = scenario(100000)
    log = tmp_path / "run.mcap"
    with Swarm(s, workdir=tmp_path / "w", log=str(log), progress=True,
               hub_args=["--pace", "0.02"]) as sw:  # fmt: skip
        sw.start()
        while hub_step(sw, log) < 45:
            pass
        sw.hub.send_signal(signal.SIGTERM)
        t0 = time.monotonic()
        assert sw.hub.wait(timeout=20) == 143
        assert time.monotonic() - t0 < 5
    rec = open_recording(log)
    last = rec.last_step()
    assert last is not None and last[1] >= 45 and not rec.truncated
    oh = report(log)
    assert oh["complete"], oh["report_problems"]
    rows = sent_rows(log)
    assert max(st for _e, st, _s in rows) >= last[1] - 1
    local_log = tmp_path / "local.mcap"
    run_up(scenario(last[1]), transport="local", progress=False, log=str(local_log))
    ref = sent_rows(local_log)
    assert {k: v for k, v in rows.items() if k[1] < last[1]} == {
        k: v for k, v in ref.items() if k[1] < last[1]
    }
    # the last step: an agent that had End first never sent (and never recorded) its
    # telemetry; one that sent it recorded all of it
    assert all(ref[k] == v for k, v in rows.items() if k[1] == last[1])
