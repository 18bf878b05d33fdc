"""Bad input at the command line gets one line naming the field and what is allowed, exit status
2 and no traceback; `skycell up` stopped by SIGTERM writes its summary so far, marked
interrupted, and exits 128 + 15; progress in a log that is not a terminal comes as whole lines.
Every test runs the real CLI (.venv/bin/skycell) as a subprocess."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

SKYCELL = str(Path(sys.executable).with_name("skycell"))
ROOT = Path(__file__).resolve().parents[1]


def run(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SKYCELL, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT,
        stdin=subprocess.DEVNULL,
    )  # fmt: skip


def refused(r: subprocess.CompletedProcess, *words: str) -> str:
    """The one error line of a refused command; it names `words`."""
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr
    errors = [ln for ln in r.stderr.splitlines() if "error:" in ln]
    assert len(errors) == 1, r.stderr
    for w in words:
        assert w in errors[0], (w, errors[0])
    return errors[0]


@pytest.mark.parametrize("cmd", [["simulate"], ["eval", "--method", "random"]])
@pytest.mark.parametrize("runs", ["0", "-3", "many"])
def test_runs_must_be_positive(cmd, runs):
    refused(run(*cmd, "--runs", runs, "--steps", "2"), "--runs", ">= 1")


def test_a_binary_scenario_file(tmp_path):
    f = tmp_path / "s.toml"
    f.write_bytes(bytes(range(256)) * 4)
    refused(run("simulate", "--scenario", str(f)), "--scenario", "TOML", str(f))


def test_a_binary_users_csv(tmp_path):
    f = tmp_path / "users.csv"
    f.write_bytes(b"x,y\n" + bytes(range(128, 256)) * 8)
    refused(run("simulate", "--scenario", "dublin", "--csv", str(f), "--steps", "2"), "csv_path")
    f.write_bytes(b"x,y\n1,\x002\n")  # a NUL byte: csv's own refusal
    refused(run("simulate", "--scenario", "dublin", "--csv", str(f), "--steps", "2"), "csv_path")


def test_a_seed_past_uint64_on_zenoh():
    line = refused(run("up", "--seed", str(2**64), "--agents", "2", "--steps", "2", "--no-log"))
    assert "seed" in line and "2**64-1" in line
    assert run("up", "--seed", str(2**64 - 1), "--agents", "2", "--steps", "2", "--no-log",
               "--method", "hover").returncode == 0  # fmt: skip


def test_a_port_in_use():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
        extra = ["--insecure"] if "--insecure" in run("hub", "--help").stdout else []
        r = run("hub", "--agents", "2", "--listen", endpoint, *extra, timeout=60)
    refused(r, endpoint, "address already in use")


def test_progress_in_a_log_is_lines_not_frames(tmp_path):
    r = run("simulate", "--steps", "300", "--policy", "hover")
    assert r.returncode == 0, r.stderr
    assert "\r" not in r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("simulate:")]
    assert 5 <= len(lines) <= 11, r.stderr  # one per 10 %, and the last
    assert "100%" in lines[-1] and "step/s" in lines[-1]


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["zenoh", "local"])
def test_up_stopped_by_sigterm_writes_its_summary_so_far(tmp_path, transport):
    """Either transport: the summary of the steps run so far, marked, exit 128 + 15; the
    in-process run's recording is closed with that summary in it."""
    out = tmp_path / "summary.json"
    err = tmp_path / "err.log"
    log = ["--log", str(tmp_path / "run.mcap")] if transport == "local" else ["--no-log"]
    with open(err, "w") as ferr:
        p = subprocess.Popen(
            [SKYCELL, "up", "--agents", "2", "--method", "random", "--steps", "100000",
             "--transport", transport, *log, "--summary-json", str(out)],
            stdout=subprocess.DEVNULL, stderr=ferr, stdin=subprocess.DEVNULL, cwd=ROOT,
        )  # fmt: skip
        try:
            t_end = time.monotonic() + 120
            while " step (" not in err.read_text():  # the first progress line: steps run
                assert p.poll() is None and time.monotonic() < t_end, err.read_text()
                time.sleep(0.2)
            p.send_signal(signal.SIGTERM)
            rc = p.wait(timeout=30)
        finally:
            if p.poll() is None:
                p.kill()
    text = err.read_text()
    assert rc == 128 + signal.SIGTERM, text
    assert "Traceback" not in text
    assert "interrupted by SIGTERM" in text
    summary = json.loads(out.read_text())
    assert summary["interrupted"] == "SIGTERM"
    assert 0 < summary["steps"] < 100000
    assert summary["transport"] == transport
    if transport == "local":
        from skycell.tools.recording.mcap_read import open_recording

        rec = open_recording(tmp_path / "run.mcap")
        assert not rec.truncated
        assert rec.summary()["steps"] == summary["steps"]
        assert rec.summary()["interrupted"] == "SIGTERM"
