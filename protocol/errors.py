"""The one exception of the protocol: a refused message.

Every message crosses a process boundary, so any of them can be truncated, stale (another schema
version), forged or simply wrong. The codec refuses such a message with one :class:`ProtocolError`
that says which message type, which field, what value and what is allowed, so a log line is
enough to find the sender's bug. Receivers count and log refusals with protocol/rejects.py's
`RejectLog`, so that one bad packet never stops a long run.
"""

from __future__ import annotations

from typing import Any

_MISSING: Any = object()


class ProtocolError(ValueError):
    """A message refused by the codec.

    ``kind`` is the message type name (``"message"`` when the bytes never got as far as a known
    type), ``field`` the offending field, ``detail`` what was wrong and what is allowed.
    ``reason`` is a short machine-readable category (``malformed``, ``not_array``,
    ``unknown_tag``, ``version``, ``arity``, ``type``, ``nonfinite``, ``range``,
    ``unknown_agent``, ``action``, ``unexpected``) so rejections can be counted by cause.
    """

    def __init__(
        self,
        kind: str,
        field: str,
        detail: str,
        *,
        reason: str = "invalid",
        value: Any = _MISSING,
    ) -> None:
        self.kind = kind
        self.field = field
        self.detail = detail
        self.reason = reason
        self.value = None if value is _MISSING else value
        super().__init__(f"{kind}.{field}: {detail}")
