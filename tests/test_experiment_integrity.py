"""A campaign's cells.sha256.json (tools/experiment/files.py): every file --report-only and
--export read back is hash-checked; a changed, swapped, missing or unlisted file is refused in
one line naming it, before anything is written; a folder of an older skycell (no manifest)
is read with a warning and exported with a manifest computed from the copies."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from skycell.tools.cli import main
from skycell.tools.experiment import files
from skycell.tools.experiment.runner import run_experiment

EXP = ["channel", "--schedule", "smoke", "--methods", "mad,random"]
CELLS = 9  # 3 channel points x (mad x 2 training seeds + random once)


def _snapshot(folder: Path) -> dict[str, tuple[int, int]]:
    return {str(p): (p.stat().st_mtime_ns, p.stat().st_size) for p in folder.rglob("*")}


def _sums(folder: Path) -> dict[str, str]:
    return json.loads((folder / files.CELLS_MANIFEST).read_text())["sha256"]


def _report(out: Path, *extra: str) -> int:
    return main(["experiment", *EXP, "--out", str(out), "--report-only", "--quiet", *extra])


@pytest.fixture(scope="module")
def campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("integrity") / "channel-smoke"
    run_experiment("channel", "smoke", out=out, workers=2, methods=["mad", "random"],
                   progress=False)  # fmt: skip
    return out


@pytest.fixture
def copy(campaign, tmp_path):
    dest = tmp_path / "copy"
    shutil.copytree(campaign, dest)
    return dest


def _refused(capsys, path: Path, words: str) -> str:
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert f"'{path}'" in err and words in err, err
    return err


def test_the_driver_lists_every_finished_cell_s_files_as_it_finishes(campaign, capsys):
    sums = _sums(campaign)
    done = files.finished(campaign)
    assert len(done) == CELLS
    assert sorted(sums) == sorted(files.campaign_files(campaign, done))
    assert {n.rsplit("/", 1)[-1] for n in sums} == {"experiment.json", *files.COMMITTED}
    assert _report(campaign) == 0 and capsys.readouterr().err == ""


def test_a_flipped_byte_is_refused_naming_the_file_and_nothing_is_written(copy, capsys):
    path = copy / "cells" / "a2g-ee" / "mad" / "seed-1" / "eval.json"
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    before = _snapshot(copy)
    tables = {n: (copy / n).read_bytes() for n in files.TABLES}
    assert _report(copy) == 2
    _refused(capsys, path, "is damaged or was changed since it was written")
    assert _snapshot(copy) == before
    assert {n: (copy / n).read_bytes() for n in files.TABLES} == tables
    # the driver and --export refuse it too, before writing anything
    assert main(["experiment", *EXP, "--out", str(copy), "--quiet"]) == 2
    _refused(capsys, path, "delete its cell folder to compute the cell again")
    dest = copy.parent / "dest"
    assert _report(copy, "--export", str(dest)) == 2
    _refused(capsys, path, "SHA-256")
    assert _snapshot(copy) == before and not dest.exists()
    # even with --allow-unverified: a changed file is never adopted
    assert _report(copy, "--allow-unverified") == 2
    _refused(capsys, path, "is damaged or was changed")
    assert _snapshot(copy) == before


def test_an_eval_json_swapped_between_two_cells_is_refused(copy, capsys):
    a = copy / "cells" / "a2g-ee" / "mad" / "seed-0" / "eval.json"
    b = copy / "cells" / "a2g-ee" / "mad" / "seed-1" / "eval.json"
    keep = a.read_bytes()
    a.write_bytes(b.read_bytes())
    b.write_bytes(keep)
    before = _snapshot(copy)
    assert _report(copy) == 2
    _refused(capsys, a, "is damaged or was changed")
    assert _snapshot(copy) == before


def test_a_listed_file_gone_is_refused_and_a_deleted_cell_is_computed_again(copy, capsys):
    cell = copy / "cells" / "a2g-ee" / "random" / "seed-0"
    (cell / "cell.json").unlink()
    before = _snapshot(copy)
    assert _report(copy) == 2
    _refused(capsys, cell / "cell.json", "is listed in cells.sha256.json but missing")
    assert _snapshot(copy) == before
    # the remedy the refusals give: delete the cell folder; its entries no longer count,
    # and the run that computes it again lists its new files
    shutil.rmtree(cell)
    assert _report(copy) == 0
    res = run_experiment("channel", "smoke", out=copy, methods=["random"], progress=False)
    assert res["computed"] == 1
    assert sorted(_sums(copy)) == sorted(files.campaign_files(copy, files.finished(copy)))
    capsys.readouterr()
    assert _report(copy) == 0 and capsys.readouterr().err == ""


def test_without_a_manifest_a_warning_and_export_writes_one_that_verifies(copy, capsys):
    (copy / files.CELLS_MANIFEST).unlink()  # a campaign of an older skycell
    for name in files.TABLES:
        (copy / name).unlink()
    dest = copy.parent / "exported"
    assert _report(copy, "--export", str(dest)) == 0
    out, err = capsys.readouterr()
    assert err.count("\n") == 1 and "warning" in err and files.CELLS_MANIFEST in err, err
    assert f"{CELLS} finished cells are not hash-checked" in err
    assert "computed from the copies" in out
    assert all((copy / n).is_file() for n in files.TABLES)  # the report is still built
    assert not (copy / files.CELLS_MANIFEST).exists()  # nothing claims to vouch for it
    done = files.finished(dest)
    assert len(done) == CELLS
    assert sorted(_sums(dest)) == sorted(files.campaign_files(dest, done))
    assert files.check(dest, done, allow=False) is True
    assert _report(dest) == 0 and capsys.readouterr().err == ""
    # and the exported manifest guards its copies
    path = dest / "cells" / "a2g-paper" / "mad" / "seed-0" / "greedy.csv"
    path.write_text(path.read_text().replace(",", ";", 1))
    assert _report(dest) == 2
    _refused(capsys, path, "is damaged or was changed")


def test_export_copies_the_manifest_for_the_files_it_copies(copy, capsys):
    dest = copy.parent / "exported"
    assert _report(copy, "--export", str(dest)) == 0
    assert "checked against" in capsys.readouterr().out
    # only what a campaign commits is listed (no training manifest, checkpoint or replay)
    assert _sums(dest) == _sums(copy)
    assert all(not k.endswith((".pt", ".npz", "manifest.json")) for k in _sums(dest))
    assert files.check(dest, files.finished(dest), allow=False) is True


def test_allow_unverified_adopts_an_unlisted_cell_with_a_warning(copy, capsys):
    folder = "cells/a2g-ee/random/seed-0"
    sums = _sums(copy)
    want = {k: v for k, v in sums.items() if k.startswith(folder + "/")}
    kept = {k: v for k, v in sums.items() if k not in want}
    assert len(want) == 2  # a reference policy's cell: cell.json and eval.json
    (copy / files.CELLS_MANIFEST).write_text(
        json.dumps({"format": files.CELLS_FORMAT, "sha256": kept})
    )  # as if an older skycell had finished it in a folder copied with its manifest
    before = _snapshot(copy)
    assert _report(copy) == 2
    _refused(capsys, copy / folder / "cell.json", "is not in cells.sha256.json")
    assert _snapshot(copy) == before
    assert _report(copy, "--allow-unverified") == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "1 finished cell(s)" in err and "adopted unverified" in err
    assert _sums(copy) == sums  # hashed as the files are
    assert _report(copy) == 0 and capsys.readouterr().err == ""


def test_a_damaged_manifest_is_refused_naming_it(copy, capsys):
    path = copy / files.CELLS_MANIFEST
    path.write_text(path.read_text()[:50])
    before = _snapshot(copy)
    assert _report(copy) == 2
    _refused(capsys, path, "not a readable campaign manifest")
    path.write_text(json.dumps({"format": "something else", "sha256": {}}))
    assert _report(copy) == 2
    _refused(capsys, path, "not a skycell campaign manifest")
    assert _snapshot(copy).keys() == before.keys()
