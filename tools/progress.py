"""Progress of long work: a tqdm bar on a terminal, plain lines in a log.

A tqdm bar redraws itself with carriage returns; written to a file (a CI log, `2> run.log`,
`docker logs`) that becomes thousands of frames glued into one line. `progress_bar(...)` returns a
real tqdm when the stream is a terminal and otherwise a `LineProgress`, which takes the same
calls (update, set_postfix, set_description, reset, close, n, total, context manager) and
prints a whole line only every `every` percent of the total (and at the end), with the rate and
an estimate of the time left. One helper for every command:

    from skycell.tools.progress import progress_bar
    bar = progress_bar(total=steps, desc="train cmad", unit="step", disable=not show)
"""

from __future__ import annotations

import os
import sys
import time
from typing import IO, Any

__all__ = ["LineProgress", "progress_bar"]

EVERY_PCT = 10.0  # a line per 10 % of the work in a log


def _is_tty(stream: IO[str]) -> bool:
    try:
        return stream.isatty()
    except (AttributeError, ValueError):  # closed or not a file
        return False


def progress_bar(
    total: int | float | None = None,
    desc: str = "",
    unit: str = "it",
    disable: bool = False,
    leave: bool = True,
    file: IO[str] | None = None,
    every_pct: float = EVERY_PCT,
    **tqdm_kw: Any,
) -> Any:
    """A tqdm bar on a terminal; elsewhere a LineProgress printing a line every `every_pct`
    percent. SKYCELL_PROGRESS=lines or =bar forces one or the other."""
    stream = file if file is not None else sys.stderr
    force = os.environ.get("SKYCELL_PROGRESS", "")
    if force == "bar" or (force != "lines" and _is_tty(stream)):
        from tqdm import tqdm

        return tqdm(
            total=total, desc=desc, unit=unit, disable=disable, leave=leave, file=stream,
            **tqdm_kw,
        )  # fmt: skip
    return LineProgress(total, desc, unit, disable=disable, file=stream, every_pct=every_pct)


def _duration(s: float) -> str:
    s = int(max(s, 0))
    if s >= 3600:
        return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"
    return f"{s // 60}:{s % 60:02d}"


class LineProgress:
    """tqdm's calls, printed as one line per `every_pct` percent (module docstring)."""

    def __init__(
        self,
        total: int | float | None,
        desc: str = "",
        unit: str = "it",
        *,
        disable: bool = False,
        file: IO[str] | None = None,
        every_pct: float = EVERY_PCT,
    ):
        self.total = total
        self.desc = desc
        self.unit = unit
        self.disable = disable
        self.file = file if file is not None else sys.stderr
        self.every = max(every_pct, 0.0) / 100.0
        self.n: int | float = 0
        self.postfix = ""
        self.lines = 0  # lines written, for tests
        self._t0 = time.monotonic()
        self._next = self.every
        self._closed = False

    # ---- what tqdm offers ---------------------------------------------------------------
    def update(self, n: int | float = 1) -> None:
        self.n += n
        if self.disable or not self.total:
            return
        frac = self.n / self.total
        if frac >= self._next and frac < 1.0:
            self._line()
            while self._next <= frac:
                self._next += self.every or 1.0

    def set_postfix(self, ordered_dict: Any = None, refresh: bool = True, **kw: Any) -> None:
        items = dict(ordered_dict or {}, **kw)
        self.postfix = ", ".join(f"{k}={v}" for k, v in items.items())

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = s

    def set_description(self, desc: str | None = None, refresh: bool = True) -> None:
        self.desc = desc or ""

    def reset(self, total: int | float | None = None) -> None:
        self.n = 0
        if total is not None:
            self.total = total
        self._t0 = time.monotonic()
        self._next = self.every

    def refresh(self) -> None:
        pass

    def write(self, s: str) -> None:
        print(s, file=self.file, flush=True)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if not self.disable and self.n:
            self._line()

    def __enter__(self) -> LineProgress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ---- the line -------------------------------------------------------------------------
    def _line(self) -> None:
        dt = time.monotonic() - self._t0
        rate = self.n / dt if dt > 0 else 0.0
        head = f"{self.desc}: " if self.desc else ""
        if self.total:
            pct = 100.0 * self.n / self.total
            left = (self.total - self.n) / rate if rate > 0 else 0.0
            body = f"{pct:3.0f}% {self.n:g}/{self.total:g} {self.unit}"
            timing = f"{_duration(dt)} elapsed, {_duration(left)} left, {rate:,.1f} {self.unit}/s"
        else:
            body, timing = f"{self.n:g} {self.unit}", f"{_duration(dt)} elapsed"
        more = f" [{self.postfix}]" if self.postfix else ""
        print(f"{head}{body} ({timing}){more}", file=self.file, flush=True)
        self.lines += 1
