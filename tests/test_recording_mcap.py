"""MCAP recording by the hub (hub/recording/) read back by the project's reader and by the
rerun CLI: real runs of the in-process swarm, real files, a real hub process killed mid-run."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest

from skycell.hub.run_summary import METRIC_KEYS
from skycell.protocol.bus import LocalEndpoint
from skycell.protocol.codec import decode
from skycell.protocol.messages import Action, Observation
from skycell.tools import scenario as sc
from skycell.tools.recording.mcap_read import episode_figures, open_recording
from skycell.tools.swarm.up import run_up

RERUN = Path(sys.executable).with_name("rerun")
ENV = {**os.environ, "RERUN_ANALYTICS": "0", "TQDM_DISABLE": "1"}


def _scenario(method: str, agents: int = 6, steps: int = 40, episodes: int = 2):
    return sc.load(
        "paper-gmm",
        [f"steps={steps}", f"method={method}", f"uavs.count={agents}", f"episodes={episodes}"],
    )


@pytest.fixture(scope="module")
def cmad_run(tmp_path_factory):
    """A 2-episode CMAD run, recorded, with every bus publish counted by key."""
    sent: Counter[str] = Counter()
    original = LocalEndpoint.publish

    def counting(self, key, payload):
        sent[key] += 1
        return original(self, key, payload)

    LocalEndpoint.publish = counting
    try:
        path = tmp_path_factory.mktemp("rec") / "cmad.mcap"
        scenario = _scenario("cmad")
        summary = run_up(scenario, transport="local", progress=False, log=str(path))
    finally:
        LocalEndpoint.publish = original
    return scenario, summary, path, sent


def test_metrics_read_back_equal_the_summary(cmad_run):
    scenario, summary, path, _ = cmad_run
    rec = open_recording(path)
    per_episode = summary["per_episode"]
    assert len(per_episode) == scenario.episodes
    episodes = rec.episodes()
    assert [e["episode"] for e in episodes] == list(range(scenario.episodes))
    for ep, expected in enumerate(per_episode):
        metrics = rec.metrics(ep)
        assert [m["step"] for m in metrics] == list(range(1, scenario.world.steps + 1))
        rebuilt = episode_figures(metrics)
        for key, value in expected.items():
            assert rebuilt[key] == pytest.approx(value, rel=1e-9, abs=1e-12), key
            assert episodes[ep][key] == pytest.approx(value, rel=1e-12), key
    assert rec.summary()["energy_efficiency_bits_per_joule"] == pytest.approx(
        summary["energy_efficiency_bits_per_joule"]
    )
    assert not rec.truncated


def test_every_message_sent_is_in_the_file(cmad_run):
    scenario, summary, path, sent = cmad_run
    rec = open_recording(path)
    counts = rec.counts()
    hub_seen = {k: n for k, n in sent.items() if "/o/" in k or "/a/" in k or k.endswith("/e")}
    assert hub_seen, "nothing was counted"
    for key, n in hub_seen.items():
        assert counts.get(key) == n, key
    per_agent = scenario.episodes * (scenario.world.steps + 1)
    for j in range(scenario.world.uavs.count):
        assert counts[f"sc/o/{j}"] == per_agent
        assert counts[f"sc/a/{j}"] == per_agent
    assert counts["/world"] == per_agent
    # the telemetry accounting: one row per telemetry message actually published
    tel_sent = sum(n for k, n in sent.items() if "/t/" in k)
    rows = [row for _, m in rec.decoded(["/telemetry"]) for row in m["links"]]
    assert len(rows) == tel_sent == summary["overhead_messages"] > 0
    assert 8 * sum(r[2] for r in rows) == summary["overhead_payload_bits"]
    assert 8 * sum(r[3] for r in rows) == summary["overhead_wire_bits"]


def test_raw_bytes_identity_and_scenario(cmad_run):
    scenario, _, path, _ = cmad_run
    rec = open_recording(path)
    ident = rec.identity
    assert ident["method"] == "cmad" and ident["seed"] == str(scenario.seed)
    assert ident["git_commit"] and ident["mcap"] == "1.6.0"
    assert rec.scenario["world"]["uavs"]["count"] == scenario.world.uavs.count
    worlds = {(w["episode"], w["step"]): w for _, w in rec.decoded(["/world"])}
    n_obs = 0
    for m in rec.messages(["sc/o/2", "sc/a/2"]):
        msg = decode(m.data)  # the codec's own bytes: they decode as sent
        if m.topic == "sc/o/2":
            assert isinstance(msg, Observation) and msg.agent == 2
            w = worlds[(msg.episode, msg.step)]
            assert msg.pos == pytest.approx(tuple(w["pos"][2]), rel=1e-6)
            assert msg.alive == w["alive"][2]
            n_obs += 1
        else:
            assert isinstance(msg, Action) and msg.agent == 2
    assert n_obs == len(worlds)
    topics = rec.topics()
    assert topics["sc/o/2"] == "skycell.protocol.Observation"
    assert topics["/world"] == "skycell.World"


def test_rerun_cli_accepts_the_file(cmad_run):
    path = cmad_run[2]
    out = subprocess.run(
        [str(RERUN), "mcap", "check", str(path)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert "/world" in out.stdout and "Error" not in out.stdout + out.stderr
    info = subprocess.run(
        [str(RERUN), "mcap", "info", str(path)], capture_output=True, text=True, env=ENV, timeout=60
    )
    assert info.returncode == 0 and "zstd" in info.stdout


def _start_hub(path: Path, new_session: bool = False) -> subprocess.Popen:
    cmd = [
        sys.executable,
        "-m",
        "skycell.tools.cli",
        "up",
        "--transport",
        "local",
        "--method",
        "random",
        "--agents",
        "8",
        "--steps",
        "100000",
        "--log",
        str(path),
        "--quiet",
    ]
    return subprocess.Popen(
        cmd,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=new_session,
    )


def _wait_for_steps(proc: subprocess.Popen, path: Path, steps: int, timeout: float = 40.0):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        assert proc.poll() is None, proc.stderr.read().decode()
        if path.exists() and path.stat().st_size > 0:
            last = open_recording(path).last_step()
            if last is not None and last[1] >= steps:
                return last
        time.sleep(0.2)
    raise AssertionError(f"no {steps} steps recorded in {timeout} s")


def _rerun_check(path: Path, recover: bool = False) -> None:
    """`rerun mcap check` accepts the file (with --recover: rebuilds a missing summary)."""
    cmd = [str(RERUN), "mcap", "check", *(["--recover"] if recover else []), str(path)]
    check = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=60)
    assert check.returncode == 0, check.stdout + check.stderr
    if recover:
        assert "/world" in check.stdout, check.stderr
    else:
        assert "Error" not in check.stdout + check.stderr


def _check_partial(path: Path, min_steps: int):
    rec = open_recording(path)
    steps = [w["step"] for _, w in rec.decoded(["/world"])]
    assert steps == list(range(len(steps))) and len(steps) > min_steps
    metrics = rec.metrics(0)
    assert [m["step"] for m in metrics] == list(range(1, len(metrics) + 1))
    assert rec.identity["method"] == "random" and rec.scenario
    obs = rec.counts()["sc/o/0"]
    assert obs >= len(steps)  # each recorded step's observations came before it
    return rec


def test_sigkill_of_the_hub_leaves_a_finished_file(tmp_path):
    """The writer process outlives a SIGKILLed hub: it sees its input end, records
    `hub_lost` and finishes the file with every chunk the hub had handed over."""
    path = tmp_path / "killed.mcap"
    proc = _start_hub(path)
    try:
        _wait_for_steps(proc, path, 120)
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    t0 = time.monotonic()
    while open_recording(path).truncated and time.monotonic() - t0 < 20:
        time.sleep(0.2)
    rec = _check_partial(path, 120)
    assert not rec.truncated
    events = [e["kind"] for _, e in rec.decoded(["/events"])]
    assert events[-1] == "hub_lost" and "run_end" not in events
    _rerun_check(path)


def test_sigkill_of_hub_and_writer_leaves_a_readable_file(tmp_path):
    """Both killed at once (the process group): no footer, yet everything up to the last
    chunk written is readable, by the project's reader and by `rerun mcap check --recover`."""
    path = tmp_path / "killed.mcap"
    proc = _start_hub(path, new_session=True)
    try:
        _wait_for_steps(proc, path, 120)
        time.sleep(0.5)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    rec = _check_partial(path, 120)
    assert rec.truncated  # no footer: the writer never finished
    _rerun_check(path, recover=True)


def test_sigterm_finishes_the_file(tmp_path):
    path = tmp_path / "terminated.mcap"
    proc = _start_hub(path)
    try:
        _wait_for_steps(proc, path, 60)
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=20)
    assert proc.returncode == 128 + signal.SIGTERM
    rec = open_recording(path)
    events = [e for _, e in rec.decoded(["/events"])]
    assert not rec.truncated
    assert events[-1]["kind"] == "run_end" and events[-1]["reason"] == "signal"
    assert any(e["kind"] == "signal" and e["signal"] == "SIGTERM" for e in events)
    _rerun_check(path)


def test_mcap_library_reads_it_through_the_summary_and_indexes(cmad_run):
    """The recorder writes its MCAP records itself: mcap's own seeking reader (summary,
    chunk indexes, message indexes) must see every message the streaming reader sees."""
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader

    path = cmad_run[2]
    ours = open_recording(path).counts(bundled=True)
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        stats = summary.statistics
        assert stats.message_count == sum(ours.values())
        assert {summary.channels[c].topic: n for c, n in stats.channel_message_counts.items()} == (
            ours
        )
        seen: Counter[str] = Counter(ch.topic for _, ch, _ in reader.iter_messages())
        assert dict(seen) == ours
        times = [m.log_time for _, _, m in reader.iter_messages(log_time_order=False)]
        assert times == sorted(times) and len(set(times)) == len(times)  # strictly increasing
        for ci in summary.chunk_indexes:  # every channel's message index is where it says
            assert ci.compression == "zstd" and ci.message_index_offsets
    with open(path, "rb") as f:  # every record parses, message indexes included
        kinds = Counter(type(r).__name__ for r in StreamReader(f, emit_chunks=True).records)
    assert kinds["MessageIndex"] >= kinds["Chunk"] > 1 and kinds["Footer"] == 1


@pytest.mark.parametrize("writer", ["process", "inline"])
def test_world_records_hold_every_step_across_small_chunks(tmp_path, writer):
    """/world and /metrics are packed a chunk at a time (fixed-layout msgpack): with chunks of
    7 steps, deaths and two episodes, every record still equals the world's StepInfo and the
    metrics still rebuild each episode's summary, whether the writer is a process of its own
    or the hub's thread."""
    import numpy as np

    from skycell.hub.recording import Recorder
    from skycell.tools.swarm.local_swarm import run_local

    scenario = sc.load(
        "paper-gmm",
        ["steps=30", "method=random", "uavs.count=5", "episodes=2", "uavs.battery_mah=20"],
    )
    path = tmp_path / "small-chunks.mcap"
    rec = Recorder(path, scenario.to_dict(), {"transport": "local"}, flush_steps=7, writer=writer)
    seen = []

    def keep(hub, info):
        seen.append(
            (
                hub.episode,
                {k: np.array(v[0]) for k, v in vars(info).items() if isinstance(v, np.ndarray)},
                int(info.step),
            )
        )

    run = run_local(scenario, recorder=rec, on_step=keep)
    rec.close()
    worlds = [w for _, w in open_recording(path).decoded(["/world"])]
    assert len(worlds) == len(seen) == 2 * 31
    for w, (ep, info, step) in zip(worlds, seen, strict=True):
        assert (w["episode"], w["step"]) == (ep, step)
        np.testing.assert_allclose(w["pos"], info["pos"], rtol=1e-6)
        assert w["alive"] == info["alive"].tolist()
        assert w["executed"] == info["executed"].tolist()
        assert w["score"] == info["score"].tolist()
        assert w["neighbours"] == info["neighbours"].tolist()
        np.testing.assert_allclose(w["energy_left"], info["energy_left"], rtol=1e-6)
        np.testing.assert_array_equal(np.frombuffer(w["serving"], "<i2"), info["serving"])
        np.testing.assert_allclose(
            np.frombuffer(w["user_pos"], "<f4").reshape(-1, 2), info["user_pos"], rtol=1e-6
        )
    rec_ = open_recording(path)
    deaths = [e for _, e in rec_.decoded(["/events"]) if e["kind"] == "death"]
    assert deaths, "the small battery should kill some UAVs"
    for ep, expected in enumerate(run.hub.counters.episode_summaries):
        rebuilt = episode_figures(rec_.metrics(ep))
        for key in METRIC_KEYS:
            assert rebuilt[key] == pytest.approx(expected[key], rel=1e-9, abs=1e-12), key


def test_docs_print_the_schemas_the_recorder_writes():
    """docs/RECORDING.md shows every hub channel's JSON Schema: each equals the code's."""
    import json
    import re

    from skycell.protocol.recording import SCHEMAS

    doc = (Path(__file__).resolve().parents[1] / "docs" / "RECORDING.md").read_text()
    for name, schema in SCHEMAS.items():
        m = re.search(r"`" + re.escape(name) + r"`\n\n```json\n(.*?)\n```", doc, re.S)
        assert m, f"docs/RECORDING.md lacks the schema of {name}"
        assert json.loads(m.group(1)) == schema, f"docs/RECORDING.md: {name} differs"


def test_a_recording_path_that_cannot_be_written_fails_at_once(tmp_path):
    """The file is opened in the hub before the writer starts: a bad path is an OSError that
    names it, not a writer that dies later."""
    from skycell.hub.recording import Recorder

    target = tmp_path / "a-directory.mcap"
    target.mkdir()
    with pytest.raises(IsADirectoryError, match="a-directory.mcap"):
        Recorder(target, {}, {})
    with pytest.raises(ValueError, match="writer"):
        Recorder(tmp_path / "x.mcap", {}, {}, writer="thread")


@pytest.mark.parametrize("transport", ["local", "zenoh"])
def test_protocol_bundles_read_back_per_key_with_their_sim_time(tmp_path, transport):
    """Recording version 3 writes each step's protocol messages as one /protocol bundle: the
    in-process hub hands them over as a batch, the Zenoh hub one by one as they arrive. On
    both, the reader gives them back per key, in order, with the very bytes, a sequence number
    per key and the sim time of the step they belong to (an observation of step t and the
    action answering it both at t * dt)."""
    scenario = _scenario("cmad", agents=3, steps=12, episodes=1)
    path = tmp_path / f"{transport}.mcap"
    run_up(scenario, transport=transport, progress=False, log=str(path))
    rec = open_recording(path)
    dt_ns = round(scenario.world.dt * 1e9)
    bundled = rec.counts(bundled=True)
    assert 0 < bundled["/protocol"] < sum(rec.counts()[f"sc/o/{j}"] for j in range(3))
    assert not any(k.startswith("sc/") for k in bundled)  # no per-key channels any more
    for j in range(3):
        got = list(rec.messages([f"sc/o/{j}", f"sc/a/{j}"]))
        obs = [(m, decode(m.data)) for m in got if m.topic == f"sc/o/{j}"]
        acts = [(m, decode(m.data)) for m in got if m.topic == f"sc/a/{j}"]
        assert [o.step for _, o in obs] == list(range(scenario.world.steps + 1))
        assert all(isinstance(o, Observation) and o.agent == j for _, o in obs)
        assert all(isinstance(a, Action) and a.agent == j for _, a in acts)
        assert {a.step for _, a in acts} == set(range(scenario.world.steps + 1))
        for m, msg in obs + acts:
            assert m.publish_time == msg.step * dt_ns, (m.topic, msg.step)
        assert [m.sequence for m, _ in obs] == list(range(len(obs)))
    assert rec.topics()["sc/o/1"] == "skycell.protocol.Observation"
    assert rec.topics()["sc/a/1"] == "skycell.protocol.Action"
