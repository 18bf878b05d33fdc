"""tools/bench/against.py: the A/B comparison of two trees' benchmark tables. The timing itself
is never asserted (docs/BENCHMARKS.md holds the numbers); what is tested is that the tables are
read as printed and that a verdict needs every round to agree."""

from __future__ import annotations

import pytest

from skycell.tools.bench import SECTIONS, against

TABLE = """## World step benchmark

| case | per step | run-steps/s | target | |
| --- | ---: | ---: | ---: | --- |
| 1 run, 8 UAVs x 400 users | 150 us | 6,686 | <= 150 us | **met** |
| 2000 runs, 8 UAVs x 400 users | 70.2 ms | 28,481 | >= 25,000 run-steps/s | **met** |

text between tables ends the first

| | 8 x `MADDPG.update` | one `MaddpgGroup.flush` | speed-up |
| --- | ---: | ---: | ---: |
| updates only | 36.74 (38.40) | 16.97 (16.99) | 2.16x |
"""


def test_tables_are_read_with_their_units_and_rows():
    cells = against.parse_tables(TABLE)
    head = "case | per step | run-steps/s | target | "
    assert cells[(head, "1 run, 8 UAVs x 400 users", "per step")] == pytest.approx(150e-6)
    assert cells[(head, "2000 runs, 8 UAVs x 400 users", "per step")] == pytest.approx(0.0702)
    assert cells[(head, "2000 runs, 8 UAVs x 400 users", "run-steps/s")] == 28481
    # "<= 150 us" and "**met**" are not numbers; the first number of "36.74 (38.40)" counts
    assert (head, "1 run, 8 UAVs x 400 users", "target") not in cells
    m = " | 8 x `MADDPG.update` | one `MaddpgGroup.flush` | speed-up"
    assert cells[(m, "updates only", "8 x `MADDPG.update`")] == pytest.approx(36.74)
    assert cells[(m, "updates only", "speed-up")] == pytest.approx(2.16)
    assert len(cells) == 7
    # only the cells printed with a time unit are times: a column such as "telemetry wait ms"
    # holding 0.02 is 0.02, not 20 ms
    assert cells.times == {
        (head, "1 run, 8 UAVs x 400 users", "per step"),
        (head, "2000 runs, 8 UAVs x 400 users", "per step"),
    }
    assert against._fmt(0.0702, True) == "70.20 ms" and against._fmt(0.02, False) == "0.02"


def _round(step_s: float, rate: float) -> dict:
    return {("t", "case", "per step"): step_s, ("t", "case", "run-steps/s"): rate}


def test_a_case_is_slower_only_when_every_round_says_so_beyond_the_noise():
    old = [_round(1.0, 100.0), _round(1.0, 100.0), _round(1.0, 100.0)]
    slower = [_round(1.3, 80.0), _round(1.25, 75.0), _round(1.4, 85.0)]
    rows, unmatched = against.compare(slower, old, noise=0.10)
    verdicts = {r[2]: r[-1] for r in rows}
    assert unmatched == 0
    # a longer step and a lower rate are both slower: the direction follows the column
    assert verdicts == {"per step": "**slower**", "run-steps/s": "**slower**"}
    faster = [_round(0.7, 130.0), _round(0.8, 125.0), _round(0.75, 140.0)]
    assert {r[-1] for r in against.compare(faster, old, 0.10)[0]} == {"faster"}
    # one round the other way: noise, whatever the median says
    mixed = [_round(1.5, 60.0), _round(1.5, 60.0), _round(0.9, 110.0)]
    assert {r[-1] for r in against.compare(mixed, old, 0.10)[0]} == {"same within noise"}
    # every round slower, but within the band: noise
    near = [_round(1.05, 96.0)] * 3
    assert {r[-1] for r in against.compare(near, old, 0.10)[0]} == {"same within noise"}


def test_cells_of_one_tree_only_are_counted_not_compared():
    old = [{("t", "a", "ms"): 1.0, ("t", "gone", "ms"): 2.0}] * 2
    new = [{("t", "a", "ms"): 1.0, ("t", "new", "ms"): 2.0}] * 2
    rows, unmatched = against.compare(new, old, 0.10)
    assert [r[1] for r in rows] == ["a"] and unmatched == 2


def test_a_bad_section_or_tree_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit):
        against.main([str(tmp_path)])
    assert ".venv/bin/python not found" in capsys.readouterr().err
    (tmp_path / ".venv" / "bin").mkdir(parents=True)
    (tmp_path / ".venv" / "bin" / "python").write_text("")
    with pytest.raises(SystemExit):
        against.main([str(tmp_path), "--only", "world,nope"])
    err = capsys.readouterr().err
    assert "unknown section(s) ['nope']" in err and "allowed: " + ", ".join(SECTIONS) in err
    with pytest.raises(SystemExit):
        against.main([str(tmp_path), "--rounds", "1"])
    assert "--rounds: at least 2" in capsys.readouterr().err
