"""`python -m skycell.tools.bench.against DIR`: this tree's benchmarks against another checkout's,
side by side, for a change that must not make anything slower (a refactor, a dependency bump).

Why a tool of its own: on a shared machine two runs made at different times differ by more
than most regressions (docs/BENCHMARKS.md saw 1.3-1.8x between a quiet and a loaded hour), so
the two trees' sections run alternately, A B A B, each in a fresh interpreter of its own tree
(DIR/.venv/bin/python, its own code and bench modules), and what is compared is the ratio of
each table cell within a round. A case is called slower or faster only when every round
agrees and the median ratio is past the noise band (--noise, default 10 %).

Every section's Markdown tables are parsed: rows are matched by their first cell and columns by
their header, so a section that changed its layout between the trees compares what it still
shares and says how many rows it could not match.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

from skycell.tools.bench import SECTIONS

_NUM = re.compile(r"^\**\s*(-?[\d,]*\.?\d+)\s*(us|ms|s|MiB|x|%)?\b")
_UNIT_S = {"us": 1e-6, "ms": 1e-3, "s": 1.0}


class Cells(dict):
    """{(table header, row label, column header): value}, and which of its keys are times
    (`times`), so that a unitless figure is never printed as one."""

    def __init__(self) -> None:
        super().__init__()
        self.times: set[tuple[str, str, str]] = set()


def parse_tables(markdown: str) -> Cells:
    """{(table header, row label, column header): value} of every numeric cell of every
    Markdown table; times in seconds, other units as printed. A cell such as "16.97 (16.99)"
    counts by its first number."""
    out = Cells()
    header: list[str] | None = None
    for line in markdown.splitlines():
        line = line.strip()
        if not line.startswith("|"):
            header = None
            continue
        cells = [c.strip() for c in line.strip("|").split("|")]
        if header is None:
            header = cells
            continue
        if all(set(c) <= set("-: ") for c in cells):
            continue  # the separator row
        key = " | ".join(header)
        for col, cell in zip(header[1:], cells[1:], strict=False):
            m = _NUM.match(cell)
            if m is None:
                continue
            value = float(m.group(1).replace(",", "")) * _UNIT_S.get(m.group(2) or "", 1.0)
            out[(key, cells[0], col)] = value
            if m.group(2) in _UNIT_S:
                out.times.add((key, cells[0], col))
    return out


def higher_is_better(column: str) -> bool:
    """Throughputs (run-steps/s, steps/s, speed-ups) are better higher; times, memory and
    counts lower."""
    c = column.lower()
    return "/s" in c or "per second" in c or "speed-up" in c


def run_section(python: str, cwd: Path, module: str, quick: bool) -> str:
    code = (
        "import importlib, sys; "
        f"sys.stdout.write(importlib.import_module({module!r}).run(quick={quick!r}))"
    )
    res = subprocess.run([python, "-c", code], capture_output=True, text=True, cwd=cwd)
    if res.returncode != 0:
        raise RuntimeError(f"{module} in {cwd} failed:\n{res.stderr[-3000:]}")
    return res.stdout


def commit_of(tree: Path) -> str:
    res = subprocess.run(
        ["git", "-C", str(tree), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    )
    dirty = subprocess.run(
        ["git", "-C", str(tree), "status", "--porcelain", "--untracked-files=no"],
        capture_output=True,
        text=True,
    ).stdout.strip()
    return (res.stdout.strip() or "?") + (" + uncommitted changes" if dirty else "")


def compare(
    rounds_new: list[dict], rounds_old: list[dict], noise: float
) -> tuple[list[tuple], int]:
    """Per shared numeric cell: (table, row, column, old median, new median, median ratio
    new/old, min ratio, max ratio, verdict); and how many cells only one tree had."""
    shared = set.intersection(*(set(r) for r in rounds_new + rounds_old))
    every = set.union(*(set(r) for r in rounds_new + rounds_old))
    rows = []
    for key in sorted(shared, key=lambda k: (k[0], k[1], k[2])):
        olds = [r[key] for r in rounds_old]
        news = [r[key] for r in rounds_new]
        if min(olds) <= 0 or min(news) <= 0:
            continue  # a count of zero, or a signed figure: no ratio
        ratios = [n / o for n, o in zip(news, olds, strict=True)]
        med = statistics.median(ratios)
        worse = (lambda q: q < 1.0) if higher_is_better(key[2]) else (lambda q: q > 1.0)
        if all(worse(q) for q in ratios) and abs(med - 1.0) > noise:
            verdict = "**slower**"
        elif all(not worse(q) and q != 1.0 for q in ratios) and abs(med - 1.0) > noise:
            verdict = "faster"
        else:
            verdict = "same within noise"
        rows.append(
            (*key, statistics.median(olds), statistics.median(news), med, min(ratios),
             max(ratios), verdict)
        )  # fmt: skip
    return rows, len(every) - len(shared)


def _fmt(v: float, is_time: bool) -> str:
    if v == 0:
        return "0"
    if not is_time:
        return f"{v:,.3g}" if abs(v) < 1000 else f"{v:,.0f}"
    if abs(v) < 1e-3:
        return f"{v * 1e6:.1f} us"
    if abs(v) < 1.0:
        return f"{v * 1e3:.2f} ms"
    return f"{v:,.3g}" if abs(v) < 1000 else f"{v:,.0f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("other", help="the other checkout, with its own .venv (pip install -e .)")
    ap.add_argument("--only", default=",".join(SECTIONS), help="comma-separated sections")
    ap.add_argument("--rounds", type=int, default=3, help="A B rounds per section (default 3)")
    ap.add_argument("--quick", action="store_true", help="each section's short run")
    ap.add_argument("--noise", type=float, default=0.10, help="the band called noise (0.10)")
    ap.add_argument("--out", help="also write the Markdown here")
    args = ap.parse_args(argv)
    other = Path(args.other).resolve()
    py_other = other / ".venv" / "bin" / "python"
    if not py_other.is_file():
        ap.error(f"other: {py_other} not found (make a venv there: pip install -e .)")
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        ap.error(f"--only: unknown section(s) {unknown}; allowed: {', '.join(SECTIONS)}")
    if args.rounds < 2:
        ap.error("--rounds: at least 2 (one round cannot tell a change from noise)")
    here = Path(__file__).resolve().parents[2]
    out = [
        f"## This tree ({commit_of(here)}) against {other.name} ({commit_of(other)})",
        "",
        f"Command: `python -m skycell.tools.bench.against {args.other} --only "
        f"{','.join(names)} --rounds {args.rounds}{' --quick' if args.quick else ''}`. "
        f"Each section ran {args.rounds} times in each tree, alternately; ratio = this "
        f"tree / the other, per round; a case is slower or faster only where every round "
        f"agrees and the median is more than {args.noise:.0%} from 1.",
        "",
    ]
    for name in names:
        mod = SECTIONS[name]
        new, old = [], []
        times: set[tuple[str, str, str]] = set()
        t0 = time.monotonic()
        for r in range(args.rounds):
            first, second = ((here, sys.executable, new), (other, str(py_other), old))[
                :: 1 - 2 * (r % 2)
            ]
            for tree, py, into in (first, second):
                into.append(parse_tables(run_section(py, tree, mod, args.quick)))
                times |= into[-1].times
            print(f"{name}: round {r + 1}/{args.rounds} ({time.monotonic() - t0:.0f} s)",
                  file=sys.stderr, flush=True)  # fmt: skip
        rows, unmatched = compare(new, old, args.noise)
        out += [f"### {name}", ""]
        out += ["| table | row | column | other | this | ratio (min-max) | |"]
        out += ["| --- | --- | --- | ---: | ---: | ---: | --- |"]
        for table, row, col, o, n, med, lo, hi, verdict in rows:
            key = (table, row, col)
            short = table if len(table) <= 40 else table[:37] + "..."
            out.append(
                f"| {short} | {row} | {col} | {_fmt(o, key in times)} | {_fmt(n, key in times)} | "
                f"{med:.2f} ({lo:.2f}-{hi:.2f}) | {verdict} |"
            )
        slower = sum(r[-1] == "**slower**" for r in rows)
        out += [
            "",
            f"{len(rows)} cells compared, {slower} slower; {unmatched} cells in only one "
            f"tree's tables (a layout that changed) not compared.",
            "",
        ]
        print("\n".join(out[-(len(rows) + 6) :]), file=sys.stderr, flush=True)
    text = "\n".join(out)
    if args.out:
        Path(args.out).write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
