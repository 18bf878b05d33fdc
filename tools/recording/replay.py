"""`skycell replay RUN.mcap`: a recorded run in the Rerun viewer.

The viewer opens .mcap files itself but shows msgpack channels only as raw blobs (DESIGN.md),
so replay converts: it streams the recording (tools/recording/mcap_read.py, one chunk in memory at a
time), logs each step with `rr.log`, and sends a blueprint that opens on the right views: the
area in 3D (ground, users coloured by their serving UAV and grey when unserved, labelled UAVs
with a stem to the ground, neighbour links, each UAV's coverage footprint), time series of
energy efficiency, coverage, energy per UAV, both fairness figures and the overhead bits per
step, and the events as a text log. Timelines: `step` and `sim_time` (and `episode`).

    skycell replay RUN.mcap --spawn                # native viewer
    skycell replay RUN.mcap --save OUT.rrd         # a file for `rerun OUT.rrd`
    skycell replay RUN.mcap --web                  # web viewer on http://127.0.0.1:9090
    skycell replay RUN.mcap --screenshot OUT.png   # headless native viewer -> PNG
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from skycell.protocol.recording import (
    EPISODE,
    EVENTS,
    METRICS,
    TELEMETRY,
    WORLD,
    RecordingVersionError,
)
from skycell.tools.pipe import stdout_gone
from skycell.tools.recording.mcap_read import decode_message, open_recording

PALETTE = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (188, 189, 34),
        (23, 190, 207),
        (174, 199, 232),
        (255, 187, 120),
        (152, 223, 138),
        (255, 152, 150),
        (197, 176, 213),
        (196, 156, 148),
    ],
    dtype=np.uint8,
)
GREY = np.array((150, 150, 150), dtype=np.uint8)
DEAD = np.array((40, 40, 40), dtype=np.uint8)
TOPICS = [WORLD, METRICS, TELEMETRY, EVENTS, EPISODE]


def uav_colors(n: int) -> np.ndarray:
    return PALETTE[np.arange(n) % len(PALETTE)]


def blueprint(n_uavs: int):
    """The layout replay opens on."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial3DView(name="Area (users coloured by serving UAV)", origin="/world"),
                rrb.TextLogView(name="Events", origin="/events"),
                row_shares=[4, 1],
            ),
            rrb.Grid(
                rrb.TimeSeriesView(name="Energy efficiency (bit/J)", origin="/metrics/ee"),
                rrb.TimeSeriesView(name="Coverage (%)", origin="/metrics/coverage"),
                rrb.TimeSeriesView(name="Energy left per UAV (J)", origin="/energy/left"),
                rrb.TimeSeriesView(name="Energy per step per UAV (J)", origin="/energy/step"),
                rrb.TimeSeriesView(name="Fairness (Jain)", origin="/metrics/fairness"),
                rrb.TimeSeriesView(name="Overhead (bit / step)", origin="/overhead"),
                grid_columns=2,
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="step", state="collapsed"),
        collapse_panels=True,
    )


def _circle(cx: float, cy: float, r: float, n: int = 32) -> np.ndarray:
    a = np.linspace(0.0, 2 * math.pi, n + 1)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.zeros_like(a)], axis=1)


class _Series:
    """Buffers scalars per entity and sends them as columns (one call per many steps)."""

    def __init__(self, rec: Any, every: int = 500):
        self.rec = rec
        self.every = every
        self.rows: dict[str, tuple[list[int], list[float], list[Any]]] = {}
        self.n = 0

    def add(self, entity: str, step: int, t: float, value: Any) -> None:
        cols = self.rows.setdefault(entity, ([], [], []))
        cols[0].append(step)
        cols[1].append(t)
        cols[2].append(value)

    def tick(self) -> None:
        self.n += 1
        if self.n >= self.every:
            self.flush()

    def flush(self) -> None:
        import rerun as rr

        for entity, (steps, ts, values) in self.rows.items():
            if steps:
                rr.send_columns(
                    entity,
                    indexes=[
                        rr.TimeColumn("step", sequence=steps),
                        rr.TimeColumn("sim_time", duration=ts),
                    ],
                    columns=rr.Scalars.columns(scalars=np.asarray(values, dtype=np.float64)),
                    recording=self.rec,
                )
        self.rows = {}
        self.n = 0


def _static(rec: Any, scenario: dict[str, Any], n_uavs: int) -> None:
    import rerun as rr

    area = (scenario.get("world") or {}).get("area") or {}
    w, h = float(area.get("width", 1000.0)), float(area.get("height", 1000.0))
    rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True, recording=rec)
    rr.log(
        "world/ground",
        rr.Boxes3D(
            centers=[[w / 2, h / 2, -1.0]],
            half_sizes=[[w / 2, h / 2, 1.0]],
            colors=[(70, 90, 70)],
            fill_mode="solid",
        ),
        static=True,
        recording=rec,
    )
    grid = []
    for x in np.linspace(0, w, 11):
        grid.append([[x, 0, 0.5], [x, h, 0.5]])
    for y in np.linspace(0, h, 11):
        grid.append([[0, y, 0.5], [w, y, 0.5]])
    rr.log(
        "world/grid",
        rr.LineStrips3D(grid, colors=[(110, 130, 110)], radii=0.8),
        static=True,
        recording=rec,
    )
    names = [f"UAV {j}" for j in range(n_uavs)]
    colors = uav_colors(n_uavs)
    for j in range(n_uavs):
        for group in ("left", "step"):
            rr.log(
                f"energy/{group}/uav{j}",
                rr.SeriesLines(colors=[colors[j]], names=[names[j]]),
                static=True,
                recording=rec,
            )
    for entity, name, color in [
        ("metrics/ee/step", "EE of the step", (31, 119, 180)),
        ("metrics/ee/episode", "EE so far (Eq. 8)", (214, 39, 40)),
        ("metrics/coverage/step", "coverage of the step", (44, 160, 44)),
        ("metrics/coverage/mean", "mean coverage so far", (148, 103, 189)),
        ("metrics/fairness/users", "users (coverage so far)", (255, 127, 14)),
        ("metrics/fairness/load", "load over UAVs (step)", (23, 190, 207)),
        ("overhead/payload_bits", "payload", (140, 86, 75)),
        ("overhead/wire_bits", "on the wire", (227, 119, 194)),
    ]:
        rr.log(entity, rr.SeriesLines(colors=[color], names=[name]), static=True, recording=rec)


def convert(
    path: str | Path,
    rec: Any,
    episode: int | None = None,
    coverage: bool = True,
) -> dict[str, Any]:
    """Logs the recording at `path` into the Rerun stream `rec`; returns counts."""
    import rerun as rr

    recording = open_recording(path)
    scenario = recording.scenario
    n_uavs = int(((scenario.get("world") or {}).get("uavs") or {}).get("count", 0))
    dt = float((scenario.get("world") or {}).get("dt", 1.0))
    _static(rec, scenario, n_uavs)
    series = _Series(rec)
    colors = uav_colors(max(n_uavs, 1))
    names: list[str] = []
    stats = {"steps": 0, "events": 0, "episodes": set()}
    global_step = -1
    cur_step = 0
    last_episode = None
    # the step index (the `step` timeline) of every world record seen, by (episode, step):
    # a /telemetry record is placed at its own step, however late it was written (over
    # Zenoh the rows of a step arrive with an agent's batched report, up to 20 steps later)
    index_of: dict[tuple[int, int], int] = {}
    tel: dict[int, list[int]] = {}  # step index -> [payload bits, wire bits], summed
    for raw in recording.messages(TOPICS):
        topic, m = raw.topic, decode_message(raw)
        ep = m.get("episode", -1)
        if episode is not None and topic != EVENTS and ep != episode:
            continue
        if topic == WORLD:
            if ep != last_episode:
                last_episode = ep
            global_step += 1
            cur_step = m["step"] if episode is not None else global_step
            index_of[(ep, m["step"])] = cur_step
            t = cur_step * dt
            rr.set_time("step", sequence=cur_step, recording=rec)
            rr.set_time("sim_time", duration=t, recording=rec)
            rr.set_time("episode", sequence=max(ep, 0), recording=rec)
            _log_world(rec, m, colors, names, coverage)
            u = len(m["pos"])
            for j in range(u):
                series.add(f"energy/left/uav{j}", cur_step, t, m["energy_left"][j])
                if m["step"] >= 1:
                    series.add(f"energy/step/uav{j}", cur_step, t, m["energy"][j])
            series.tick()
            stats["steps"] += 1
            stats["episodes"].add(ep)
        elif topic == METRICS:
            s = cur_step if episode is None else m["step"]
            t = s * dt
            series.add("metrics/ee/step", s, t, m["ee"])
            series.add("metrics/ee/episode", s, t, m["ee_total"])
            series.add("metrics/coverage/step", s, t, m["coverage_pct"])
            series.add("metrics/coverage/mean", s, t, m["coverage_pct_mean"])
            series.add("metrics/fairness/users", s, t, m["fairness_users"])
            series.add("metrics/fairness/load", s, t, m["fairness_load"])
        elif topic == TELEMETRY:
            s = index_of.get((ep, m["step"]))
            if s is None:  # its world record is not in the file: its publish time says where
                s = m["step"] if episode is not None else round(raw.publish_time / (dt * 1e9))
            acc = tel.setdefault(s, [0, 0])
            acc[0] += m["payload_bits"]
            acc[1] += m["wire_bits"]
        elif topic == EVENTS:
            if episode is not None and ep not in (episode, -1):
                continue
            kind = m.get("kind", "?")
            extra = {
                k: v
                for k, v in m.items()
                if k not in ("kind", "episode", "step", "wall_time", "counts")
            }
            level = (
                "WARN"
                if kind
                in (
                    "death",
                    "missed_action",
                    "rejected",
                    "signal",
                    "stale_action",
                    "impostor_action",
                )
                else "INFO"
            )
            text = f"[ep {ep} step {m.get('step')}] {kind} " + " ".join(
                f"{k}={_short(v)}" for k, v in extra.items()
            )
            rr.log("events", rr.TextLog(text, level=level), recording=rec)
            stats["events"] += 1
    for s, (payload, wire) in sorted(tel.items()):  # one point per step: its rows added up
        series.add("overhead/payload_bits", s, s * dt, payload)
        series.add("overhead/wire_bits", s, s * dt, wire)
    series.flush()
    stats["episodes"] = sorted(stats["episodes"])
    stats["truncated"] = recording.truncated
    stats["corrupt_chunks"] = [str(c) for c in recording.corrupt]  # skipped, by step range
    return stats


def _short(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    s = str(v)
    return s if len(s) <= 60 else s[:57] + "..."


def _log_world(
    rec: Any, m: dict[str, Any], colors: np.ndarray, names: list[str], coverage: bool
) -> None:
    import rerun as rr

    pos = np.asarray(m["pos"], dtype=np.float32)
    u = len(pos)
    alive = np.asarray(m["alive"], dtype=bool)
    if len(names) != u:
        names[:] = [f"UAV {j}" for j in range(u)]
    serving = np.frombuffer(m["serving"], dtype="<i2").astype(np.int64)
    users = np.frombuffer(m["user_pos"], dtype="<f4").reshape(-1, 2)
    user_xyz = np.zeros((len(users), 3), dtype=np.float32)
    user_xyz[:, :2] = users
    user_xyz[:, 2] = 2.0
    ucol = np.where((serving >= 0)[:, None], colors[np.clip(serving, 0, u - 1) % len(colors)], GREY)
    rr.log("world/users", rr.Points3D(user_xyz, colors=ucol, radii=5.0), recording=rec)
    ccol = np.where(alive[:, None], colors[:u], DEAD)
    labels = [f"{names[j]}  C={m['score'][j]}" + ("" if alive[j] else " (dead)") for j in range(u)]
    rr.log(
        "world/uavs",
        rr.Points3D(pos, colors=ccol, radii=14.0, labels=labels, show_labels=True),
        recording=rec,
    )
    stems = [[p, [p[0], p[1], 0.0]] for p in pos]
    rr.log("world/uavs/stems", rr.LineStrips3D(stems, colors=ccol, radii=1.0), recording=rec)
    links = []
    for j, row in enumerate(m["neighbours"]):
        for k in row:
            if k > j or (k >= 0 and j not in m["neighbours"][k]):
                links.append([pos[j], pos[k]])
    rr.log(
        "world/links",
        rr.LineStrips3D(links, colors=[(255, 255, 255, 140)], radii=1.5),
        recording=rec,
    )
    if coverage:
        circles, ccols = [], []
        for j in range(u):
            mine = users[serving == j]
            if len(mine):
                r = float(np.sqrt(((mine - pos[j, :2]) ** 2).sum(axis=1)).max())
                circles.append(_circle(float(pos[j, 0]), float(pos[j, 1]), r))
                ccols.append(colors[j])
        rr.log(
            "world/coverage",
            rr.LineStrips3D(circles, colors=ccols or None, radii=2.0),
            recording=rec,
        )


# ---------------------------------------------------------------------------------------------
# Output: spawn, .rrd, web, screenshot


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rerun_exe() -> str:
    here = Path(sys.executable).with_name("rerun")
    return str(here) if here.exists() else (shutil.which("rerun") or "rerun")


def make_stream(path: str | Path):
    import rerun as rr

    return rr.RecordingStream("skycell", recording_id=f"skycell-{Path(path).stem}")


def save_rrd(
    path: str | Path, out: str | Path, episode: int | None = None, coverage: bool = True
) -> dict[str, Any]:
    """Converts the recording to an .rrd file with its blueprint; returns convert()'s stats."""
    import rerun as rr

    rec = make_stream(path)
    n_uavs = _n_uavs(path)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    rr.save(str(out), default_blueprint=blueprint(n_uavs), recording=rec)
    try:
        stats = convert(path, rec, episode=episode, coverage=coverage)
    finally:
        rec.flush()
        rec.disconnect()
    return stats


def _n_uavs(path: str | Path) -> int:
    sc = open_recording(path).scenario
    return int(((sc.get("world") or {}).get("uavs") or {}).get("count", 0))


def screenshot(
    rrd: str | Path,
    png: str | Path,
    size: str = "1600x900",
    timeout: float = 90.0,
    settle_s: float = 4.0,
) -> Path:
    """Opens `rrd` in a headless native viewer (Vulkan through Mesa's lavapipe; `make
    viewer-deps` installs it) and saves a screenshot of the whole window to `png`."""
    from rerun.experimental import ViewerClient

    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    port = _free_port()
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    log = tempfile.TemporaryFile()
    proc = subprocess.Popen(
        [
            rerun_exe(),
            "--headless",
            "--bind",
            "127.0.0.1",
            "--port",
            str(port),
            "--window-size",
            size,
            str(rrd),
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
        env=env,
        # its own process group: `rerun` is a Python launcher that starts the viewer binary
        # as a child, and terminating the launcher alone would leave the viewer running
        start_new_session=hasattr(os, "killpg"),
    )
    try:
        client = None
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if proc.poll() is not None:
                log.seek(0)
                raise RuntimeError("rerun --headless exited: " + log.read().decode()[-2000:])
            try:
                client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
                break
            except Exception:  # noqa: BLE001 - not listening yet
                time.sleep(0.3)
        if client is None:
            raise RuntimeError("the headless viewer did not come up")
        time.sleep(settle_s)  # let it load the file and lay out the blueprint
        last: Exception | None = None
        while time.monotonic() - t0 < timeout:
            try:
                if png.exists():
                    png.unlink()
                client.save_screenshot(str(png))
                if png.exists() and png.stat().st_size > 0:
                    return png
            except Exception as exc:  # noqa: BLE001 - retry until it is ready
                last = exc
            time.sleep(1.0)
        raise RuntimeError(f"no screenshot from the viewer: {last}")
    finally:
        _stop_group(proc)


def _stop_group(proc: subprocess.Popen) -> None:
    """SIGTERM to the viewer's whole process group, SIGKILL if it lingers."""
    import signal

    def send(sig: int) -> None:
        try:
            if hasattr(os, "killpg"):
                os.killpg(proc.pid, sig)
            else:  # pragma: no cover - Windows: no process groups of this kind
                proc.send_signal(sig)
        except ProcessLookupError:
            pass

    send(signal.SIGTERM)
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        send(signal.SIGKILL)
        proc.wait(timeout=10)
    # the launcher may be gone while its child still winds down: wait for the group
    t0 = time.monotonic()
    while hasattr(os, "killpg") and time.monotonic() - t0 < 10:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.1)
    send(signal.SIGKILL)


def cmd_replay(args: argparse.Namespace) -> int:
    """`skycell replay`: a damaged recording (tools/recording/mcap_read.py) is refused with one line
    naming the damaged part, exit status 2, and no .rrd of it is left; output into a pipe
    that closes early ends quietly (tools/pipe.py)."""
    from mcap.exceptions import McapError

    path = Path(args.recording)
    if not path.is_file():
        print(f"skycell replay: no such recording: {path}", file=sys.stderr)
        return 2
    try:
        return _replay(args, path)
    except (McapError, RecordingVersionError) as exc:
        if args.save:
            Path(args.save).unlink(missing_ok=True)  # no rendering of a damaged file
        print(f"skycell replay: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return stdout_gone()


def _replay(args: argparse.Namespace, path: Path) -> int:
    import rerun as rr

    n_uavs = _n_uavs(path)
    t0 = time.perf_counter()
    if args.save or args.screenshot:
        out = Path(args.save) if args.save else Path(tempfile.mkdtemp()) / "replay.rrd"
        stats = save_rrd(path, out, episode=args.episode, coverage=not args.no_coverage)
        print(
            f"wrote {out}: {stats['steps']} steps, episodes {stats['episodes']}, "
            f"{stats['events']} events in {time.perf_counter() - t0:.1f} s"
            + (
                " (recording truncated: shown up to its last complete chunk)"
                if stats["truncated"]
                else ""
            )
        )
        for c in stats["corrupt_chunks"]:
            print(f"skycell replay: warning: {c}", file=sys.stderr)
        if args.screenshot:
            png = screenshot(out, args.screenshot)
            print(f"wrote {png}")
    if args.spawn or args.web or not (args.save or args.screenshot):
        rec = make_stream(path)
        bp = blueprint(n_uavs)
        if args.web:
            url = rr.serve_grpc(recording=rec, default_blueprint=bp)
            rr.serve_web_viewer(web_port=args.web_port, open_browser=False, connect_to=url)
            print(f"web viewer: http://127.0.0.1:{args.web_port}/?url={url}")
        else:
            rr.spawn(recording=rec, default_blueprint=bp)
        stats = convert(path, rec, episode=args.episode, coverage=not args.no_coverage)
        rec.flush()
        print(f"sent {stats['steps']} steps in {time.perf_counter() - t0:.1f} s")
        if args.web:
            print("serving; Ctrl-C to stop")
            try:
                while True:
                    time.sleep(1.0)
            except KeyboardInterrupt:
                pass
    sys.stdout.flush()
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("replay", help="open a recorded run (.mcap) in the Rerun viewer")
    p.add_argument("recording", metavar="RUN.mcap")
    p.add_argument("--spawn", action="store_true", help="open the native viewer (default)")
    p.add_argument("--save", metavar="OUT.rrd", help="write a Rerun .rrd file")
    p.add_argument("--web", action="store_true", help="serve the web viewer")
    p.add_argument("--web-port", type=int, default=9090)
    p.add_argument(
        "--screenshot", metavar="OUT.png", help="render the run in a headless viewer and save a PNG"
    )
    p.add_argument("--episode", type=int, default=None, help="only this episode")
    p.add_argument("--no-coverage", action="store_true", help="no coverage footprints")
    p.set_defaults(func=cmd_replay)


def iter_steps(path: str | Path) -> Iterator[dict[str, Any]]:
    """The /world records of a recording, streamed."""
    for _, m in open_recording(path).decoded([WORLD]):
        yield m
