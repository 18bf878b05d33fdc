"""`skycell replay` to Rerun (.rrd with the expected entities and timelines, a real
screenshot of the headless viewer) and `skycell overhead` against the run's own summary."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from skycell.tools import scenario as sc
from skycell.tools.recording.overhead import report
from skycell.tools.swarm.up import run_up

ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
STEPS = 60
# the headless native viewer renders through Mesa's lavapipe (tools/viewer-deps.sh)
HAVE_VULKAN = any(Path("/usr/share/vulkan/icd.d").glob("lvp_icd*.json"))


def _run(tmp: Path, method: str, agents: int = 8, steps: int = STEPS):
    scenario = sc.load(
        "paper-gmm", [f"steps={steps}", f"method={method}", f"uavs.count={agents}", "episodes=1"]
    )
    path = tmp / f"{method}.mcap"
    return scenario, run_up(scenario, transport="local", progress=False, log=str(path)), path


@pytest.fixture(scope="module")
def replayed(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("replay")
    scenario, summary, path = _run(tmp, "cmad")
    rrd, png = tmp / "run.rrd", tmp / "shot.png"
    shot = ["--screenshot", str(png)] if HAVE_VULKAN else []
    out = subprocess.run(
        [sys.executable, "-m", "skycell.tools.cli", "replay", str(path), "--save", str(rrd), *shot],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=150,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    return scenario, summary, path, rrd, png


def _rrd_entities(rrd: Path) -> dict[str, tuple[int, set[str]]]:
    """entity -> (temporal rows, timelines) from rerun.chunk.RrdReader's store summary."""
    from rerun.chunk import RrdReader

    store = RrdReader(rrd).store()
    out: dict[str, tuple[int, set[str]]] = {}
    for line in str(store.summary()).splitlines():
        m = re.match(r"(\S+) rows=(\d+) static=(\w+) timelines=\[(.*?)\]", line.strip())
        if not m:
            continue
        rows, tls = out.get(m[1], (0, set()))
        tl = {t.strip().strip("'") for t in m[4].split(",") if t.strip()}
        out[m[1]] = (rows + (int(m[2]) if m[3] == "False" else 0), tls | tl)
    return out


def test_rrd_holds_the_entities_and_timelines(replayed):
    scenario, _, _, rrd, _ = replayed
    ents = _rrd_entities(rrd)
    n_records = STEPS + 1
    for e in ("/world/users", "/world/uavs", "/world/links", "/world/uavs/stems"):
        rows, tls = ents[e]
        assert rows == n_records, e
        assert {"step", "sim_time"} <= tls, e
    for e in ("/world/ground", "/world/grid"):
        assert e in ents and ents[e][0] == 0  # static
    for e in (
        "/metrics/ee/step",
        "/metrics/ee/episode",
        "/metrics/coverage/step",
        "/metrics/fairness/users",
        "/metrics/fairness/load",
    ):
        assert ents[e][0] == STEPS and {"step", "sim_time"} <= ents[e][1], e
    for j in range(scenario.world.uavs.count):
        assert ents[f"/energy/left/uav{j}"][0] == n_records
    assert ents["/overhead/payload_bits"][0] == n_records  # CMAD talks from step 0 on
    assert ents["/events"][0] >= 3
    verify = subprocess.run(
        [str(Path(sys.executable).with_name("rerun")), "rrd", "verify", str(rrd)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,
    )
    assert verify.returncode == 0, verify.stderr
    from rerun.chunk import RrdReader

    assert RrdReader(rrd).blueprints(), "the blueprint travels in the .rrd"


@pytest.mark.skipif(not HAVE_VULKAN, reason="no Vulkan driver: run `make viewer-deps`")
def test_screenshot_is_a_real_render(replayed):
    png = replayed[4]
    import matplotlib.image as mpimg

    img = mpimg.imread(str(png))
    assert img.ndim == 3 and img.shape[0] >= 400 and img.shape[1] >= 600
    rgb = (img[..., :3] * 255).astype(np.uint8)
    assert rgb.std() > 10.0  # not a flat image
    colours = np.unique(rgb.reshape(-1, 3) // 16, axis=0)
    assert len(colours) > 50
    # the 3D view (left) holds the users and UAVs: more than the background colour there
    left = rgb[: rgb.shape[0] * 3 // 4, : rgb.shape[1] // 2]
    assert len(np.unique(left.reshape(-1, 3) // 16, axis=0)) > 20


@pytest.mark.skipif(not HAVE_VULKAN, reason="no Vulkan driver: run `make viewer-deps`")
def test_screenshot_leaves_no_viewer_running(replayed):
    """The headless viewer (a launcher and the viewer binary it starts) is gone once
    `replay --screenshot` returns: no process is still serving this test's .rrd."""
    rrd = str(replayed[3])
    left = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            args = cmdline.read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--headless" in args and rrd.encode() in args:
            left.append(cmdline.parent.name)
    assert not left, f"viewer processes still running: {left}"


def test_overhead_report_equals_the_summary(replayed, tmp_path):
    _, summary, path, _, _ = replayed
    r = report(path)
    for key in (
        "overhead_payload_bits",
        "overhead_wire_bits",
        "overhead_messages",
        "overhead_bits_per_uav_step",
        "telemetry_message_bits",
        "paper_bound_bits_per_uav_step",
    ):
        assert r[key] == pytest.approx(summary[key]), key
    assert r["overhead_payload_bits"] > 0 and r["overhead_wire_bits"] > r["overhead_payload_bits"]
    sent = sum(u["sent_payload_bits"] for u in r["per_uav"])
    got = sum(u["received_payload_bits"] for u in r["per_uav"])
    assert sent == got == r["overhead_payload_bits"]
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "skycell.tools.cli",
            "overhead",
            str(path),
            "--json",
            "--plot",
            str(tmp_path / "oh.png"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["overhead_payload_bits"] == summary["overhead_payload_bits"]
    assert (tmp_path / "oh.png").stat().st_size > 1000


def test_mad_ddqn_overhead_is_zero(tmp_path):
    _, summary, path = _run(tmp_path, "mad", agents=4, steps=20)
    r = report(path)
    assert r["overhead_payload_bits"] == r["overhead_wire_bits"] == 0
    assert r["paper_bound_bits_per_uav_step"] == 0.0
    assert summary["overhead_payload_bits"] == 0 and r["steps"] == 21
