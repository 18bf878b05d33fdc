"""The one exception the codec raises for a refused message.

It has a module of its own so that the codec, which raises it, need not import `errors.py`,
whose `RejectLog` calls the codec: the two imported each other. `errors.py` re-exports it,
so `skycell.protocol.errors.ProtocolError` is this same class.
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
