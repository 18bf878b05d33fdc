"""The world in Foxglove's protobuf schemas (/viz/...): what lets the Rerun viewer and Foxglove
show a recording with no skycell code. A real recorded run, read by the mcap library's own
reader and converted by the `rerun` binary; plus bad input: a file of an unknown recording
version and a cut-off file."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from skycell.protocol.recording import (
    VIZ_CHANNELS,
    VIZ_POSES,
    VIZ_UAV_FIELDS,
    VIZ_UAVS,
    VIZ_USER_FIELDS,
    VIZ_USERS,
    WORLD,
    RecordingVersionError,
)
from skycell.tools import scenario as sc
from skycell.tools.recording.mcap_read import open_recording
from skycell.tools.swarm.up import run_up

RERUN = Path(sys.executable).with_name("rerun")
ENV = {**os.environ, "RERUN_ANALYTICS": "0"}
AGENTS, STEPS = 4, 25


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    scenario = sc.load(
        "paper-gmm", [f"steps={STEPS}", "method=random", f"uavs.count={AGENTS}", "episodes=1"]
    )
    path = tmp_path_factory.mktemp("fox") / "run.mcap"
    run_up(scenario, transport="local", progress=False, log=str(path))
    return scenario, path


def test_mcap_reader_finds_foxglove_schemas_on_the_world_channels(recorded):
    """mcap's own reader: protobuf schemas named foxglove.*, one message per world record on
    each /viz channel, decodable with the point counts and positions of /world."""
    import numpy as np
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
    from mcap.reader import make_reader

    scenario, path = recorded
    n_users = open_recording(path).scenario["world"]["users"]
    n_users = sum(g["count"] for g in n_users) if isinstance(n_users, list) else None
    worlds = [w for _, w in open_recording(path).decoded([WORLD])]
    got: dict[str, list] = {t: [] for t in VIZ_CHANNELS}
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for topic, name in VIZ_CHANNELS.items():
            ch = next(c for c in summary.channels.values() if c.topic == topic)
            assert ch.message_encoding == "protobuf"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "protobuf" and schema.name == name
        for _, ch, m in reader.iter_messages(topics=list(VIZ_CHANNELS)):
            cls = PosesInFrame if ch.topic == VIZ_POSES else PointCloud
            msg = cls()
            msg.ParseFromString(m.data)
            got[ch.topic].append((m.publish_time, msg))
    assert {t: len(v) for t, v in got.items()} == {t: len(worlds) for t in VIZ_CHANNELS}
    for w, (pub_u, users), (_, uavs), (_, poses) in zip(
        worlds, got[VIZ_USERS], got[VIZ_UAVS], got[VIZ_POSES], strict=True
    ):
        n = len(w["serving"]) // 2
        if n_users is not None:
            assert n == n_users
        assert users.frame_id == uavs.frame_id == poses.frame_id == "world"
        assert [f.name for f in users.fields] == list(VIZ_USER_FIELDS)
        assert [f.name for f in uavs.fields] == list(VIZ_UAV_FIELDS)
        assert len(users.data) == users.point_stride * n
        assert len(uavs.data) == uavs.point_stride * AGENTS and len(poses.poses) == AGENTS
        pts = np.frombuffer(users.data, "<f4").reshape(n, -1)
        np.testing.assert_array_equal(
            pts[:, :2], np.frombuffer(w["user_pos"], "<f4").reshape(-1, 2)
        )
        np.testing.assert_array_equal(pts[:, 3], np.frombuffer(w["serving"], "<i2"))
        up = np.frombuffer(uavs.data, "<f4").reshape(AGENTS, -1)
        np.testing.assert_allclose(up[:, :3], w["pos"], rtol=1e-6)
        assert [p.position.z for p in poses.poses] == pytest.approx([p[2] for p in w["pos"]])
        # the sim time of the world record, in the message and as its publish time
        assert users.timestamp.ToNanoseconds() == pub_u == round(w["t"] * 1e9)


@pytest.mark.skipif(not RERUN.exists(), reason="the rerun binary (rerun-sdk) is not installed")
def test_rerun_mcap_convert_makes_points3d_of_users_and_uavs(recorded, tmp_path):
    """`rerun mcap convert` (Rerun's own MCAP loader, as the viewer uses it): Points3D with
    every user and every UAV at each world record, InstancePoses3D for the poses."""
    import pyarrow as pa
    from rerun.chunk import RrdReader

    _, path = recorded
    rrd = tmp_path / "raw.rrd"
    out = subprocess.run(
        [str(RERUN), "mcap", "convert", str(path), "-o", str(rrd)],
        capture_output=True,
        text=True,
        env=ENV,
        timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    n_users = None
    points: dict[str, list[int]] = {VIZ_USERS: [], VIZ_UAVS: []}
    poses = 0
    for chunk in RrdReader(rrd).store().stream():
        ent = str(chunk.entity_path)
        batch = chunk.to_record_batch()
        cols = {f.name: i for i, f in enumerate(batch.schema)}
        pos_col = next((i for n, i in cols.items() if n.endswith("Points3D:positions")), None)
        if ent in points and pos_col is not None:
            arr = batch.column(pos_col)
            assert isinstance(arr, pa.ListArray | pa.LargeListArray)
            points[ent] += [len(v) for v in arr.to_pylist()]
        if ent == VIZ_POSES and any(n.endswith("InstancePoses3D:translations") for n in cols):
            poses += batch.num_rows
    worlds = [w for _, w in open_recording(path).decoded([WORLD])]
    n_users = len(worlds[0]["serving"]) // 2
    assert points[VIZ_UAVS] == [AGENTS] * len(worlds)
    assert points[VIZ_USERS] == [n_users] * len(worlds)
    assert poses == len(worlds)


def _with_version(src: Path, dst: Path, version: str) -> None:
    """A copy of `src` whose metadata says recording_version `version` (rewritten by mcap's
    own reader and writer: every message kept)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        w = Writer(g)
        w.start("skycell", "test")
        sids = {
            s.id: w.register_schema(s.name, s.encoding, s.data) for s in summary.schemas.values()
        }
        cids = {
            c.id: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id], c.metadata)
            for c in summary.channels.values()
        }
        for md in reader.iter_metadata():
            meta = dict(md.metadata)
            if md.name == "skycell.run":
                meta["recording_version"] = version
            w.add_metadata(md.name, meta)
        for _, ch, m in reader.iter_messages():
            w.add_message(cids[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()


def test_an_unknown_recording_version_is_refused_by_name(recorded, tmp_path):
    _, path = recorded
    bad = tmp_path / "future.mcap"
    _with_version(path, bad, "99")
    with pytest.raises(RecordingVersionError, match=r"recording_version 99; .*reads versions 1, 2"):
        open_recording(bad)
    _with_version(path, bad, "two")
    with pytest.raises(RecordingVersionError, match="'two'.*not a number"):
        open_recording(bad)
    # the source file is untouched and still reads
    assert Counter(t for t, _ in open_recording(path).decoded([WORLD]))[WORLD] == STEPS + 1


def test_a_cut_off_file_reads_up_to_its_last_whole_chunk(recorded, tmp_path):
    """A file torn in the middle of its data (a killed writer, a full disk): the reader says
    `truncated`, names the error, and yields every record before the tear."""
    _, path = recorded
    whole = [w["step"] for _, w in open_recording(path).decoded([WORLD])]
    cut = tmp_path / "cut.mcap"
    data = path.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    rec = open_recording(cut)
    steps = [w["step"] for _, w in rec.decoded([WORLD])]
    assert rec.truncated and rec.error
    assert steps == whole[: len(steps)] and len(steps) < len(whole)
    shutil.copy(path, tmp_path / "again.mcap")  # the original is intact
    assert not open_recording(tmp_path / "again.mcap").truncated
