"""Integrity at rest of a recording (docs/RECORDING.md, "Integrity"): the writer stores every
chunk's CRC-32, the reader checks it, and a chunk with flipped bits is reported by its place and
the steps it held instead of being read as other values; every other chunk still reads, value
for value, as before the damage. Every other CRC the file carries (the scenario attachment's,
the metadata's, the data section's, the summary's) refuses the file by name when it fails, and
so does anything else that is damage rather than a file cut short, which still reads up to
its last whole record. A real in-process run is recorded for it."""

from __future__ import annotations

import random
import struct
import subprocess
import sys
from io import BytesIO

import pytest
from mcap.data_stream import ReadDataStream
from mcap.records import Attachment, Footer

from skycell.hub.recording import Recorder
from skycell.protocol.recording import WORLD
from skycell.tools import scenario as sc
from skycell.tools.recording.mcap_read import Chunk, Recording, RecordingCorrupt, open_recording
from skycell.tools.recording.overhead import report
from skycell.tools.swarm.local_swarm import run_local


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


# ---- every other CRC the format carries, and what is damage rather than a cut (issue 23) ----


def cli(argv: list[str], capsys) -> tuple[int, str, str]:
    from skycell.tools.cli import main

    capsys.readouterr()
    rc = main(argv)
    got = capsys.readouterr()
    return rc, got.out, got.err


def flipped(src, dst, at: int, mask: int):
    data = bytearray(src.read_bytes())
    data[at] ^= mask
    dst.write_bytes(bytes(data))
    return dst


def uav_count_at(path) -> int:
    """The file offset of the digit of `uavs.count` in the scenario attachment."""
    data = path.read_bytes()
    att = next(r for r in Recording(path).records() if isinstance(r, Attachment))
    i = att.data.index(b'"count": 3', att.data.index(b'"uavs"')) + len(b'"count": ')
    return data.index(att.data) + i


def refused(path, capsys, *words: str) -> str:
    """`skycell overhead` of `path`: exit 2, nothing on stdout, one line on stderr naming
    the file and `words`, no traceback."""
    rc, out, err = cli(["overhead", str(path)], capsys)
    assert rc == 2 and out == "", (rc, out, err)
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert str(path) in err and all(w in err for w in words), err
    return err


def test_a_flipped_bit_in_the_recorded_scenario_is_named_not_read(recorded, tmp_path, capsys):
    """One bit turned uavs.count 3 into 7: `overhead` changed its per-UAV figures and the
    paper bound, exit 0, and `replay --save` rendered 7 UAVs. The attachment's own CRC
    (which mcap's reader skips) now refuses the file."""
    at = uav_count_at(recorded)
    bad = flipped(recorded, tmp_path / "bad.mcap", at, 0x04)
    assert bad.read_bytes()[at : at + 1] == b"7"  # still parses, as another scenario
    with pytest.raises(RecordingCorrupt, match="attachment 'scenario.json' is damaged"):
        open_recording(bad)
    refused(bad, capsys, "attachment 'scenario.json' is damaged", "CRC-32")
    rrd = tmp_path / "bad.rrd"
    rc, _out, err = cli(["replay", str(bad), "--save", str(rrd)], capsys)
    assert rc == 2 and "scenario.json" in err and "Traceback" not in err
    assert not rrd.exists()


def test_a_flipped_bit_in_the_metadata_or_the_header_is_named(recorded, tmp_path, capsys):
    """The metadata record has no CRC in MCAP: the writer's own (identity_crc32) names it,
    even in a file cut short; the data section's CRC in the DataEnd record (which the writer
    now stores and mcap's StreamReader checks) covers every record outside the chunks."""
    data = recorded.read_bytes()
    at = data.index(b"transport") + len(b"transport") + 4 + 1  # into the value "local"
    assert data[at - 1 : at + 4] == b"local"
    bad = flipped(recorded, tmp_path / "meta.mcap", at, 0x01)
    refused(bad, capsys, "metadata record 'skycell.run' is damaged")
    cut = tmp_path / "meta-cut.mcap"  # no DataEnd there: the identity's own CRC still holds
    cut.write_bytes(bad.read_bytes()[: len(data) // 2])
    refused(cut, capsys, "metadata record 'skycell.run' is damaged")
    at = data.index(b"skycell-recorder/")  # the header record's library string
    bad = flipped(recorded, tmp_path / "header.mcap", at + 2, 0x01)
    refused(bad, capsys, "data section is damaged outside its chunks")


def test_a_flipped_bit_in_the_summary_section_is_named(recorded, tmp_path, capsys):
    data = recorded.read_bytes()
    footer = Footer.read(ReadDataStream(BytesIO(data[-8 - 20 : -8])))
    assert footer.summary_start > 0 and footer.summary_crc != 0
    bad = flipped(recorded, tmp_path / "summary.mcap", footer.summary_start + 30, 0x10)
    refused(bad, capsys, "summary section", "damaged")
    # a number in a summary offset record: it parses, only the footer's CRC sees it
    assert footer.summary_offset_start > footer.summary_start
    at = footer.summary_offset_start + 9 + 1 + 2  # into the first one's group start
    bad = flipped(recorded, tmp_path / "offsets.mcap", at, 0x01)
    refused(bad, capsys, "summary section (schemas, indexes, statistics) is damaged", "CRC-32")


def test_bad_magic_empty_files_and_garbage_are_refused_in_one_line(recorded, tmp_path, capsys):
    """They gave a traceback (bad magic, empty) or exit 0 and "0 UAVs, truncated"
    (garbage after the magic)."""
    refused(flipped(recorded, tmp_path / "magic.mcap", 1, 0x20), capsys, "bad magic")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    refused(empty, capsys, "empty file")
    rng = random.Random(5)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(recorded.read_bytes()[:8] + bytes([0xAB]) + rng.randbytes(4095))
    refused(junk, capsys, "no header record after the magic")
    # 100 bytes taken out of a finished file: a record runs into the next, not a cut; the
    # hole falls in one record kind or another (chunk, message index, summary), each damaged
    data = recorded.read_bytes()
    for k in range(1, 20):
        at = len(data) * k // 20
        holed = tmp_path / f"holed-{k}.mcap"
        holed.write_bytes(data[:at] + data[at + 100 :])
        refused(holed, capsys, "damaged")


@pytest.mark.parametrize("keep", [8, 12, 40, 0.5, 0.9, -9])
def test_a_file_cut_short_is_truncated_not_damaged(recorded, tmp_path, capsys, keep):
    """A writer killed at any point leaves a prefix of the file: it reads up to its last
    whole record and says truncated, exit 0 (the magic alone, a torn header record, a torn
    chunk, all but the closing magic)."""
    data = recorded.read_bytes()
    n = keep if isinstance(keep, int) and keep > 0 else len(data) + keep
    if isinstance(keep, float):
        n = int(len(data) * keep)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:n])
    rec = open_recording(cut)
    got = [w["step"] for _, w in rec.decoded([WORLD])]
    assert rec.truncated and rec.error and not rec.corrupt
    assert got == [w["step"] for w in worlds(recorded)][: len(got)]
    rc, out, err = cli(["overhead", str(cut)], capsys)
    assert rc == 0 and "truncated" in out and err == "", (out, err)


def test_overhead_into_a_closed_pipe_is_quiet(recorded, tmp_path):
    """`skycell overhead RUN.mcap | head` gave a BrokenPipeError traceback: the reader of
    its stdout is gone before it writes; now it ends quietly, as SIGPIPE would (141)."""
    err = tmp_path / "err.txt"
    with open(err, "wb") as e:
        p = subprocess.Popen(
            [sys.executable, "-m", "skycell.tools.cli", "overhead", str(recorded), "--json",
             "--per-step"], stdout=subprocess.PIPE, stderr=e,
        )  # fmt: skip
        p.stdout.close()  # `head` has read its lines and left
        rc = p.wait(timeout=120)
    text = err.read_text()
    assert "Traceback" not in text and "BrokenPipe" not in text, text
    assert rc == 141
