"""The files of a campaign folder that are read back, and their campaign manifest.

`OUT/cells.sha256.json` (`CELLS_MANIFEST`; agent/checkpoint.py's manifest format, with its
own `CELLS_FORMAT`) holds the SHA-256 of `experiment.json` and of each finished cell's
`COMMITTED` files, keyed by their path in the folder. The rule:

- A folder **with** the manifest is a hashed campaign: before `skycell experiment` (a run,
  `--report-only` or `--export`) reads anything back, every finished cell's files must be
  listed and match. A mismatch is refused in one line naming the file (delete that cell's
  folder to compute it again); so is a file listed but missing, and a finished cell's file
  that is not listed, unless `--allow-unverified` is given: then the unlisted files are
  adopted (hashed as they are now, written into the manifest) with a warning saying how many
  cells. A mismatch is never adopted (to keep an edited file, drop its entries from the
  manifest by hand, then adopt it). A run adds each cell's entries as the cell finishes.
- A folder **without** the manifest is an unhashed campaign (written by a skycell from before
  campaign manifests, e.g. a worktree pinned to an older tag): it is read with a one-line
  warning that its files are not hash-checked, and nothing writes a manifest into it (its own
  driver would not keep it up to date); `--export DEST` writes one into DEST computed from the
  files it copies, and says so. A run into a folder with no finished cell starts a manifest.

Entries of cells without eval.json (unfinished: deleted to be recomputed, say) are ignored
and replaced when the cell finishes. The tables are outputs rebuilt from these files, so they
are not listed.
"""

from __future__ import annotations

import json
import shutil
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import Any

from skycell.protocol import atomic
from skycell.protocol.config import ConfigError

MANIFEST = "experiment.json"  # whose cells a folder holds (tools/experiment/runner.py prepare_out)
CELLS_MANIFEST = "cells.sha256.json"
CELLS_FORMAT = "skycell-campaign-manifest"
# what a campaign folder commits per finished cell (results/README.md): enough to resume
# (a cell with eval.json is never recomputed) and to rebuild every table and figure; never
# its checkpoint, replay buffers or plots
COMMITTED = ("cell.json", "eval.json", "greedy.csv", "curves.csv")
TABLES = ("cells.csv", "summary.csv", "report.md")
AGAIN = "delete its cell folder to compute the cell again"


def read_json(path: Path) -> Any:
    """A campaign file's JSON, or one line naming the file when it is damaged (a cell's
    eval.json is what marks it done: delete the cell's folder to compute it again)."""
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(
            "--out",
            str(path),
            f"is damaged ({type(exc).__name__}: {str(exc).splitlines()[0][:120]}); {AGAIN}",
        ) from None


def write_json(path: Path, data: Any) -> None:
    """`data` as indented JSON, written under a temporary name and renamed: a killed run never
    leaves a half-written file."""
    atomic.write_text(path, json.dumps(data, indent=1) + "\n")


def warn(text: str) -> None:
    print(f"skycell experiment: warning: {text}", file=sys.stderr, flush=True)


def finished(out: Path) -> list[str]:
    """Every finished cell folder under `out` (relative, forward slashes)."""
    return sorted(
        p.parent.relative_to(out).as_posix() for p in out.glob("cells/*/*/seed-*/eval.json")
    )


def campaign_files(out: Path, folders: Iterable[str]) -> list[str]:
    """experiment.json and the COMMITTED files each finished cell of `folders` holds."""
    names = [MANIFEST] if (out / MANIFEST).is_file() else []
    for f in folders:
        names += [f"{f}/{n}" for n in COMMITTED if (out / f / n).is_file()]
    return names


def read_sums(out: Path, flag: str = "--out") -> dict[str, str] | None:
    """`out`'s campaign manifest (path -> SHA-256); None when the folder has none."""
    from skycell.agent.checkpoint import CheckpointError, read_manifest

    try:
        return read_manifest(out, CELLS_MANIFEST, CELLS_FORMAT, "campaign")
    except CheckpointError as exc:
        path = out / CELLS_MANIFEST
        raise ConfigError(
            flag,
            str(path),
            f"{str(exc).removeprefix(f'{path}: ')}: restore it (from git, or the folder it was "
            "exported from)",
        ) from None


def _write_sums(out: Path, sums: dict[str, str]) -> None:
    from skycell.agent.checkpoint import write_sums

    write_sums(out / CELLS_MANIFEST, dict(sorted(sums.items())), CELLS_FORMAT)


def start(out: Path) -> bool:
    """Whether a run into `out` keeps its manifest: yes where it has one, or has no finished
    cell yet (a manifest listing experiment.json is started); no for an unhashed campaign."""
    if (out / CELLS_MANIFEST).is_file():
        return True
    if finished(out):
        return False
    _write_sums(out, {n: _sha(out / n) for n in campaign_files(out, [])})
    return True


def _sha(path: Path) -> str:
    from skycell.agent.checkpoint import sha256_file

    try:
        return sha256_file(path)
    except OSError as exc:
        raise ConfigError("--out", str(path), f"cannot be read ({exc.strerror})") from None


def check(out: Path, folders: Iterable[str | Path], allow: bool | None = None) -> bool:
    """The files of the finished cells `folders` (and experiment.json) as `out`'s manifest
    says (the rule in this module's docstring), before any is read; returns whether the
    folder is hashed. `allow` (None: whether --allow-unverified was given) adopts unlisted
    files into the manifest, with a warning."""
    folders = [Path(f).as_posix() for f in folders if (out / f / "eval.json").is_file()]
    sums = read_sums(out)
    if sums is None:
        if folders:
            warn(
                f"{out} has no {CELLS_MANIFEST} (a campaign from before campaign manifests): "
                f"the files of its {len(folders)} finished cells are not hash-checked; "
                "--export writes one into its destination"
            )
        return False
    unlisted = []
    for name in campaign_files(out, folders):
        want = sums.get(name)
        if want is None:
            unlisted.append(name)
            continue
        have = _sha(out / name)
        if have != want:
            raise ConfigError(
                "--out",
                str(out / name),
                f"is damaged or was changed since it was written (SHA-256 {have[:16]}..., "
                f"{CELLS_MANIFEST} says {want[:16]}...): "
                + (AGAIN if name != MANIFEST else "restore it (git checkout)"),
            )
    for f in folders:
        for n in COMMITTED:
            if f"{f}/{n}" in sums and not (out / f / n).is_file():
                raise ConfigError(
                    "--out", str(out / f / n), f"is listed in {CELLS_MANIFEST} but missing; {AGAIN}"
                )
    if unlisted:
        cells = sorted({n.rsplit("/", 1)[0] for n in unlisted if n != MANIFEST})
        if allow is None:
            from skycell.agent.checkpoint import allow_unverified

            allow = allow_unverified()
        if not allow:
            raise ConfigError(
                "--out",
                str(out / unlisted[0]),
                f"is not in {CELLS_MANIFEST} ({len(cells)} finished cell(s) unlisted: finished "
                "by an older skycell or copied in): give --allow-unverified to adopt them "
                f"unchecked, or {AGAIN}",
            )
        sums.update({n: _sha(out / n) for n in unlisted})
        _write_sums(out, sums)
        warn(
            f"{len(cells)} finished cell(s) of {out} not in {CELLS_MANIFEST} adopted unverified "
            "(--allow-unverified): their files are hashed as they are now"
        )
    return True


def record(out: Path, folder: str | Path) -> None:
    """A cell just finished: its entries in `out`'s manifest, replacing any earlier ones."""
    folder = Path(folder).as_posix()
    sums = {k: v for k, v in (read_sums(out) or {}).items() if not k.startswith(folder + "/")}
    sums.update({n: _sha(out / n) for n in campaign_files(out, [folder]) if n != MANIFEST})
    _write_sums(out, sums)


def export_cells(out: Path, dest: Path, allow: bool | None = None) -> int:
    """Copy what a campaign commits (experiment.json, each finished cell's COMMITTED files,
    the tables) from `out` to `dest`, checked against `out`'s manifest first when it has one,
    and write `dest`'s manifest for the files copied (from `out`'s, or computed from the
    copies when `out` has none); returns the cells copied. `dest` must be new or hold the
    same experiment and schedule; nothing else in it is touched."""
    out, dest = Path(out), Path(dest)
    held = read_json(out / MANIFEST)
    if (dest / MANIFEST).is_file():
        mine = read_json(dest / MANIFEST)
        key = ("experiment", "schedule", "schema")
        if [mine.get(k) for k in key] != [held.get(k) for k in key]:
            raise ConfigError(
                "--export",
                str(dest),
                f"holds experiment {mine.get('experiment')!r} at schedule "
                f"{mine.get('schedule')!r} (schema {mine.get('schema', 1)}), not "
                f"{held.get('experiment')!r} at {held.get('schedule')!r}: give its own folder",
            )
    cells = finished(out)
    sums = read_sums(out)
    if sums is not None:  # (an unhashed folder: --report-only has warned already)
        check(out, cells, allow)
        sums = read_sums(out)  # with what --allow-unverified adopted
    dest_sums = read_sums(dest, "--export") or {}
    dest.mkdir(parents=True, exist_ok=True)
    for name in campaign_files(out, cells):
        (dest / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(out / name, dest / name)
        dest_sums[name] = _sha(dest / name)
        if sums is not None and dest_sums[name] != sums[name]:
            raise ConfigError(
                "--out", str(out / name), "changed while it was exported: export it again"
            )
    for name in TABLES:
        if (out / name).is_file():
            shutil.copy2(out / name, dest / name)
    _write_sums(dest, dest_sums)
    return len(cells)


def export(out: Path, dest: Path) -> str:
    """`--export DEST`: export_cells, and the line that says what it did."""
    hashed = (out / CELLS_MANIFEST).is_file()
    n = export_cells(out, dest)
    how = (
        f"its {CELLS_MANIFEST} checked against {out}'s"
        if hashed
        else f"its {CELLS_MANIFEST} computed from the copies ({out} has none, so they are not "
        "checked against the campaign's own record)"
    )
    return f"experiment: {n} finished cells and the tables exported to {dest}; {how}"
