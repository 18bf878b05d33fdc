"""Integrity at rest of a recording (docs/RECORDING.md, "Integrity"): the writer stores every
chunk's CRC-32, the reader checks it, and a chunk with flipped bits is reported by its place and
the steps it held instead of being read as other values; every other chunk still reads, value
for value, as before the damage. A real in-process run is recorded for it."""

from __future__ import annotations

import struct

import pytest

from skycell.hub.recording import Recorder
from skycell.protocol.recording import WORLD
from skycell.tools import scenario as sc
from skycell.tools.local_swarm import run_local
from skycell.tools.mcap_read import Chunk, Recording, open_recording
from skycell.tools.overhead import report


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    s = sc.load("paper-gmm", ["steps=30", "method=random", "uavs.count=3", "episodes=2",
                              "users.0.count=30", "users.1.count=30"])  # fmt: skip
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    rec = Recorder(path, s.to_dict(), {"transport": "local"}, flush_steps=5)
    run_local(s, recorder=rec)
    rec.close()
    return path


def worlds(path) -> list[dict]:
    return [w for _, w in open_recording(path).decoded([WORLD])]


def chunks(path) -> list[Chunk]:
    return [r for r in Recording(path).records() if isinstance(r, Chunk)]


def step_chunk(path) -> tuple[int, Chunk]:
    """A chunk in the middle of the run that holds /world records."""
    cs = chunks(path)
    return len(cs) // 2, cs[len(cs) // 2]


def test_the_writer_stores_chunk_crcs_and_a_clean_file_checks(recorded):
    cs = chunks(recorded)
    assert len(cs) >= 8  # a chunk per 5 steps
    assert all(c.uncompressed_crc != 0 for c in cs)
    assert open_recording(recorded).check() == []


def _damaged(recorded, tmp_path, where: str):
    data = bytearray(recorded.read_bytes())
    index, c = step_chunk(recorded)
    at = bytes(data).find(c.data)
    assert at > 0 and bytes(data).find(c.data, at + 1) < 0
    if where == "data":  # bits of the compressed records
        data[at + len(c.data) // 2] ^= 0x24
    else:  # the stored CRC itself (opcode, length, 3 times, size, crc, compression, length)
        crc_at = at - 8 - (4 + len(c.compression)) - 4
        assert struct.unpack_from("<I", data, crc_at)[0] == c.uncompressed_crc
        data[crc_at] ^= 0x01
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    return bad, index


@pytest.mark.parametrize("where", ["data", "crc"])
def test_a_corrupt_chunk_is_named_with_its_steps_and_the_rest_reads(recorded, tmp_path, where):
    clean = worlds(recorded)
    bad, index = _damaged(recorded, tmp_path, where)
    rec = open_recording(bad)
    got = [w for _, w in rec.decoded([WORLD])]
    assert not rec.truncated
    assert [c.index for c in rec.corrupt] == [index]
    c = rec.corrupt[0]
    if where == "crc":
        assert "CRC-32" in c.reason
    # the missing records are exactly those between the steps it names
    key = lambda w: (w["episode"], w["step"])  # noqa: E731
    missing = [key(w) for w in clean if key(w) not in {key(g) for g in got}]
    assert missing, "the damaged chunk held no world record"
    assert c.after is not None and c.before is not None
    assert all(c.after < m < c.before for m in missing)
    assert [key(w) for w in clean if c.after < key(w) < c.before] == missing
    assert f"after episode {c.after[0]} step {c.after[1]}" in str(c)
    # everything else is read as before, value for value
    assert got == [w for w in clean if key(w) not in set(missing)]
    assert open_recording(bad).check() == rec.corrupt
    out = report(bad)  # skycell overhead says so, and that the figures are not whole
    assert out["complete"] is False and out["corrupt_chunks"] == [str(c)]
