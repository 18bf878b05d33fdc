"""The reject log: a malformed message is counted and logged, and the run goes on.

Long runs must not die of one bad packet: receivers go through :meth:`RejectLog.safe_decode`,
which counts and logs the refusal (protocol/errors.py's `ProtocolError`) and hands back
``None``, and the counts by cause go into the run's summary.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from .codec import decode
from .errors import ProtocolError

log = logging.getLogger("skycell.protocol")


class RejectLog:
    """Counts refused messages by (kind, reason) and logs them without flooding the log.

    Each (kind, reason) pair logs its first ``burst`` rejections in full, then at most one line
    per ``interval_s`` seconds that also says how many were suppressed since: a sender gone bad
    at 10^4 messages per second must not turn the log into the bottleneck.
    """

    def __init__(
        self,
        *,
        burst: int = 5,
        interval_s: float = 10.0,
        logger: logging.Logger | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.burst = burst
        self.interval_s = interval_s
        self.logger = logger or log
        self.clock = clock
        self.total = 0
        self._counts: dict[tuple[str, str], int] = {}
        self._last_logged: dict[tuple[str, str], float] = {}
        self._suppressed: dict[tuple[str, str], int] = {}
        self.logged = 0  # lines actually written, for tests of the rate limit

    def reject(self, err: ProtocolError, *, source: str | None = None) -> None:
        """Counts one refusal and logs it if the rate limit allows."""
        key = (err.kind, err.reason)
        n = self._counts.get(key, 0) + 1
        self._counts[key] = n
        self.total += 1
        now = self.clock()
        if n > self.burst and now - self._last_logged.get(key, -float("inf")) < self.interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        suppressed = self._suppressed.pop(key, 0)
        self._last_logged[key] = now
        self.logged += 1
        where = f" from {source}" if source else ""
        more = f" ({suppressed} similar suppressed)" if suppressed else ""
        self.logger.warning("rejected message%s: %s%s", where, err, more)

    def counts(self) -> dict[tuple[str, str], int]:
        """Rejections so far, keyed by (kind, reason)."""
        return dict(self._counts)

    def safe_decode(self, data: bytes, *, source: str | None = None, **kw: Any) -> Any | None:
        """`codec.decode` that counts and returns ``None`` instead of raising ProtocolError."""
        try:
            return decode(data, **kw)
        except ProtocolError as err:
            self.reject(err, source=source)
            return None
