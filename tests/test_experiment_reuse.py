"""`--reuse-from`: a cell another campaign computed stands for this campaign's only when it
computes the same thing, and then it gives what computing it here gives.

Real campaigns at the smoke schedule: uav-count's 8-UAV points and channel's a2g points are
the same world (8 UAVs, a2g, paper-gmm) spelt with other overrides; channel's disk point is
not. CMAD-DDQN (a learner: training, greedy curve) and hover (a reference) only, to keep it
to seconds."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from skycell.protocol.config import ConfigError
from skycell.tools.experiment.runner import run_experiment

METHODS = ["cmad", "hover"]
# what only says where, when and how fast a cell was computed (and where it was copied from)
WHERE = {"provenance", "cell_wall_s", "finished", "reused_from", "run_wall_s", "wall_s",
         "run_steps_per_second"}  # fmt: skip


def _eval(out: Path, point: str, method: str, seed: int) -> dict:
    return json.loads((out / "cells" / point / method / f"seed-{seed}" / "eval.json").read_text())


@pytest.fixture(scope="module")
def campaigns(tmp_path_factory):
    """uav-count computed; channel computed from scratch; channel again reusing uav-count."""
    root = tmp_path_factory.mktemp("reuse")
    source = root / "uav-count"
    run_experiment("uav-count", "smoke", out=source, methods=METHODS, progress=False)
    fresh = root / "channel-fresh"
    run_experiment("channel", "smoke", out=fresh, methods=METHODS, progress=False)
    reused = root / "channel-reused"
    result = run_experiment(
        "channel", "smoke", out=reused, methods=METHODS, progress=True, reuse_from=source
    )
    return source, fresh, reused, result


def test_the_same_world_is_reused_and_equals_computing_it(campaigns):
    source, fresh, reused, result = campaigns
    # a2g-ee and a2g-paper: 2 CMAD-DDQN seeds and hover each; disk-ee computed
    assert result["cells"] == 9 and result["computed"] == 3
    for point, twin in (("a2g-ee", "8-ee"), ("a2g-paper", "8-paper")):
        for method, seed in (("cmad", 0), ("cmad", 1), ("hover", 0)):
            mine = _eval(reused, point, method, seed)
            assert mine["reused_from"]["cell"] == f"cells/{twin}/{method}/seed-{seed}"
            assert mine["reused_from"]["experiment"] == "uav-count"
            assert mine["cell"]["point"] == point and mine["cell"]["experiment"] == "channel"
            computed = _eval(fresh, point, method, seed)
            assert {k: v for k, v in mine.items() if k not in WHERE} == {
                k: v for k, v in computed.items() if k not in WHERE
            }
            cell = Path("cells") / point / method / f"seed-{seed}"
            if method == "cmad":  # the learning curve's markers too
                assert (reused / cell / "greedy.csv").read_text() == (
                    fresh / cell / "greedy.csv"
                ).read_text()
            assert not (reused / cell / "checkpoint").exists()
    for method, seed in (("cmad", 0), ("cmad", 1), ("hover", 0)):
        assert "reused_from" not in _eval(reused, "disk-ee", method, seed)


def test_the_report_counts_the_reused_cells_compute_once(campaigns):
    _, fresh, reused, _ = campaigns
    rows = (reused / "cells.csv").read_text().splitlines()
    header = rows[0].split(",")
    col = header.index("reused_from")
    marked = [r.split(",")[col] for r in rows[1:]]
    assert sorted(m for m in marked if m) == sorted(
        f"uav-count/cells/{p}/{m}/seed-{s}"
        for p in ("8-ee", "8-paper")
        for m, s in (("cmad", 0), ("cmad", 1), ("hover", 0))
    )
    assert "6 of these cells were computed once, by uav-count" in (reused / "report.md").read_text()
    assert "computed once" not in (fresh / "report.md").read_text()


def test_an_unfinished_cell_gives_way_to_the_finished_copy(campaigns, tmp_path, capsys):
    source, _, reused, _ = campaigns
    out = tmp_path / "channel"
    shutil.copytree(reused, out)
    cell = out / "cells" / "a2g-ee" / "cmad" / "seed-1"
    before = json.loads((cell / "eval.json").read_text())
    (cell / "eval.json").unlink()  # as a stopped training leaves it: no eval.json
    (cell / "progress.json").write_text("{}")
    result = run_experiment(
        "channel", "smoke", out=out, methods=METHODS, report_only=True, reuse_from=source
    )
    assert result["missing"] == 0
    assert "1 cell(s) reused" in capsys.readouterr().err
    assert json.loads((cell / "eval.json").read_text()) == before
    assert not (cell / "progress.json").exists()
    # and the folder's manifest lists the copy: a plain rebuild checks it without complaint
    run_experiment("channel", "smoke", out=out, methods=METHODS, report_only=True)


def test_a_cell_of_another_commit_is_not_reused(campaigns, tmp_path, capsys):
    source, _, _, _ = campaigns
    out = tmp_path / "channel"
    out.mkdir()
    held = json.loads((source / "experiment.json").read_text())
    (out / "experiment.json").write_text(
        json.dumps({**held, "experiment": "channel", "commit": "0" * 40})
    )
    with pytest.raises(ConfigError, match="holds no finished cell"):
        run_experiment(
            "channel", "smoke", out=out, methods=METHODS, report_only=True, reuse_from=source
        )
    assert not (out / "cells").exists()
    # and the line says why: the source's cells are of another commit, named
    said = capsys.readouterr().err
    assert "0 cell(s) reused" in said
    finished = len(list(source.glob("cells/*/*/*/eval.json")))
    assert f"passed over for another commit: {finished} at {held['commit'][:12]}" in said


def test_a_folder_that_is_no_campaign_is_refused_before_anything_is_written(tmp_path):
    empty = tmp_path / "nothing"
    empty.mkdir()
    out = tmp_path / "out"
    for bad in (empty, tmp_path / "missing"):
        with pytest.raises(ConfigError) as err:
            run_experiment("channel", "smoke", out=out, methods=METHODS, reuse_from=bad)
        assert "--reuse-from" in str(err.value) and "experiment.json" in str(err.value)
    assert not out.exists()
