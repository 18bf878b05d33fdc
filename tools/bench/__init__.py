"""`make bench`: run every benchmark section and write docs/BENCHMARKS.md.

Each section is a module with `run(quick: bool) -> str` returning Markdown, measured side by
side within the section (ratios, not absolute numbers, are what survives a shared, noisy
machine). `python -m skycell.tools.bench --only world,learn --quick` runs a subset quickly.
"""

from __future__ import annotations

import argparse
import datetime as dt
import platform
import subprocess
import sys
import time
from pathlib import Path

SECTIONS = {
    "world": "skycell.tools.bench.world",
    "channel": "skycell.tools.bench.channel",
    "learn": "skycell.tools.bench.learn",
    "eval": "skycell.tools.bench.eval",
    "swarm": "skycell.tools.bench.swarm",
    "record": "skycell.tools.bench.record",
}
OUT = Path(__file__).resolve().parents[2] / "docs" / "BENCHMARKS.md"


def machine() -> str:
    import numpy as np
    import torch

    try:
        cores = len(__import__("os").sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        cores = __import__("os").cpu_count()
    return (
        f"{platform.processor() or platform.machine()}, {cores} cores, Python "
        f"{platform.python_version()}, numpy {np.__version__}, torch {torch.__version__}"
    )


def run_section(module: str, quick: bool) -> str:
    """One section in a fresh interpreter, so no section inherits another's threads, caches
    or heap (a learner benchmark run after the world's measured 20 % slower in-process)."""
    code = (
        "import importlib, sys; "
        f"sys.stdout.write(importlib.import_module({module!r}).run(quick={quick!r}))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"{module} failed:\n{res.stderr[-3000:]}")
    return res.stdout


def _sections(text: str) -> list[tuple[str, str]]:
    """(heading, text) of every `## ` section of a Markdown file, in order."""
    out: list[tuple[str, str]] = []
    for chunk in ("\n" + text).split("\n## ")[1:]:
        out.append((chunk.splitlines()[0].strip(), "## " + chunk.rstrip() + "\n"))
    return out


def kept_sections(path: Path, written: list[str]) -> list[str]:
    """The sections of the existing file that this run did not write (a section written by
    hand, such as the cluster or container benchmarks, or one of a module not run this time
    with --only), so regenerating some sections never drops the others. A module whose
    heading changed leaves its old section behind, to be deleted by hand."""
    if not path.is_file():
        return []
    new = {h for text in written for h, _ in _sections(text)}
    return [text for h, text in _sections(path.read_text()) if h not in new]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--only", default=",".join(SECTIONS), help="comma-separated sections")
    ap.add_argument("--quick", action="store_true", help="short runs (for a smoke check)")
    ap.add_argument("--out", default=str(OUT), help="where to write the Markdown")
    args = ap.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in SECTIONS]
    if unknown:
        print(f"bench: unknown section(s) {unknown}; allowed: {', '.join(SECTIONS)}")
        return 2
    command = "make bench" if not argv else "python -m skycell.tools.bench " + " ".join(argv)
    parts = [
        "# Benchmarks",
        "",
        f"Produced by `{command}` on {dt.date.today().isoformat()} ({machine()}).",
        "Every ratio below was measured side by side in one run; absolute numbers move with "
        "the load of this shared machine.",
        "",
    ]
    written = []
    for name in names:
        t0 = time.perf_counter()
        print(f"bench: {name} ...", flush=True)
        written.append(run_section(SECTIONS[name], args.quick).rstrip() + "\n")
        print(f"bench: {name} done in {time.perf_counter() - t0:.0f} s", flush=True)
    parts += written + kept_sections(Path(args.out), written)
    Path(args.out).write_text("\n".join(parts))
    print(f"bench: wrote {args.out}")
    return 0
