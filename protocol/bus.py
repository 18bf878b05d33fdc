"""The transport interface, and the in-process bus that carries the same bytes as Zenoh.

Hub and agents only ever see a `Transport`: publish bytes on a key, get called back with
(key, bytes). The Zenoh implementation runs callbacks on Zenoh's threads; `LocalBus` runs them
on the caller's thread, in FIFO order, only when `pump()` is called. No threads and a fixed
order make an in-process run deterministic, and since the payloads are the codec's bytes
either way, the same seed gives the same trajectory on both: the equivalence the whole project
rests on (tests/test_golden_run.py holds a seeded run's summary on both transports).

Key matching is the subset of Zenoh's that the protocol uses: an exact key, or a subscription
ending in ``/**``, which (as in Zenoh) matches the prefix itself and anything below it; a bare
``**`` matches every key.
"""

from __future__ import annotations

import logging
from collections import deque
from collections.abc import Callable
from typing import Protocol, runtime_checkable

from .accounting import wire_bytes

log = logging.getLogger("skycell.protocol.bus")

Callback = Callable[[str, bytes], None]


@runtime_checkable
class Transport(Protocol):
    def publish(self, key: str, payload: bytes) -> None: ...
    def subscribe(self, key: str, callback: Callback) -> None: ...
    def close(self) -> None: ...


def _check_key(key: str, *, subscription: bool) -> None:
    if type(key) is not str or not key or key.startswith("/") or key.endswith("/") or "//" in key:
        raise ValueError(f"invalid key expression {key!r}")
    wild = key == "**" or key.endswith("/**")
    body = key if not wild else key[:-3]
    if any(c in body for c in "*$?#"):
        raise ValueError(f"key {key!r}: the local bus supports only a trailing '/**' wildcard")
    if wild and not subscription:
        raise ValueError(f"cannot publish on a wildcard key {key!r}")


def key_matches(sub: str, key: str) -> bool:
    """Whether subscription `sub` (exact or ending in '/**') covers the concrete `key`."""
    if sub == "**":
        return True
    if sub.endswith("/**"):
        head = sub[:-3]
        return key == head or key.startswith(head + "/")
    return sub == key


class _Sub:
    __slots__ = ("seq", "key", "callback", "endpoint")

    def __init__(self, seq: int, key: str, callback: Callback, endpoint: LocalEndpoint) -> None:
        self.seq = seq
        self.key = key
        self.callback = callback
        self.endpoint = endpoint


class LocalEndpoint:
    """One participant's handle on a `LocalBus`; counts what it published, per key."""

    def __init__(self, bus: LocalBus, name: str) -> None:
        self.bus = bus
        self.name = name
        self.closed = False
        self.bytes_published: dict[str, int] = {}
        self.messages_published: dict[str, int] = {}

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            raise RuntimeError(f"endpoint {self.name!r} is closed")
        self.bus._publish(self, key, payload)

    def subscribe(self, key: str, callback: Callback) -> None:
        if self.closed:
            raise RuntimeError(f"endpoint {self.name!r} is closed")
        self.bus._subscribe(self, key, callback)

    def close(self) -> None:
        """Drops this endpoint's subscriptions (like a closed Zenoh session: what is still
        queued for it is not delivered). Closing twice is harmless."""
        if not self.closed:
            self.closed = True
            self.bus._drop(self)

    def __repr__(self) -> str:
        return f"LocalEndpoint({self.name!r}{', closed' if self.closed else ''})"


class LocalBus:
    """In-process, deterministic, threadless pub/sub carrying bytes.

    `publish` only enqueues; `pump` delivers in publication order, to the matching subscribers
    in subscription order, until the queue is empty (messages published by callbacks during a
    pump are delivered in the same pump). A callback's exception propagates out of `pump`
    unless ``raise_errors=False``, then it is logged and delivery goes on, as Zenoh does.
    """

    def __init__(self, *, raise_errors: bool = True) -> None:
        self.raise_errors = raise_errors
        self._queue: deque[tuple[str, bytes, str]] = deque()
        self._subs: list[_Sub] = []
        self._match_cache: dict[str, list[_Sub]] = {}
        self._seq = 0
        self._endpoints: dict[str, LocalEndpoint] = {}
        self.bytes_published: dict[str, int] = {}
        self.messages_published: dict[str, int] = {}
        self.wire_bytes_published: dict[str, int] = {}  # as Zenoh would put them on the wire
        self.delivered = 0
        self.errors = 0

    def endpoint(self, name: str) -> LocalEndpoint:
        """A new participant handle; names are unique so tests can tell who published what."""
        if name in self._endpoints and not self._endpoints[name].closed:
            raise ValueError(f"endpoint name {name!r} is already in use")
        ep = LocalEndpoint(self, name)
        self._endpoints[name] = ep
        return ep

    @property
    def pending(self) -> int:
        return len(self._queue)

    def _publish(self, ep: LocalEndpoint, key: str, payload: bytes) -> None:
        _check_key(key, subscription=False)
        if type(payload) is not bytes:
            if not isinstance(payload, bytearray | memoryview):
                raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
            payload = bytes(payload)  # a later change to the caller's buffer must not leak in
        n = len(payload)
        self._queue.append((key, payload, ep.name))
        self.bytes_published[key] = self.bytes_published.get(key, 0) + n
        self.messages_published[key] = self.messages_published.get(key, 0) + 1
        self.wire_bytes_published[key] = self.wire_bytes_published.get(key, 0) + wire_bytes(n, key)
        ep.bytes_published[key] = ep.bytes_published.get(key, 0) + n
        ep.messages_published[key] = ep.messages_published.get(key, 0) + 1

    def _subscribe(self, ep: LocalEndpoint, key: str, callback: Callback) -> None:
        _check_key(key, subscription=True)
        if not callable(callback):
            raise TypeError("callback must be callable")
        self._seq += 1
        self._subs.append(_Sub(self._seq, key, callback, ep))
        self._match_cache.clear()

    def _drop(self, ep: LocalEndpoint) -> None:
        self._subs = [s for s in self._subs if s.endpoint is not ep]
        self._match_cache.clear()

    def _matching(self, key: str) -> list[_Sub]:
        subs = self._match_cache.get(key)
        if subs is None:
            subs = self._match_cache[key] = [s for s in self._subs if key_matches(s.key, key)]
        return subs

    def pump(self, limit: int | None = None) -> int:
        """Delivers queued messages until none is left; returns the number of callback
        invocations. With `limit`, stops after the message during which that many deliveries
        were reached (a guard against two callbacks feeding each other forever)."""
        n = 0
        queue = self._queue
        while queue and (limit is None or n < limit):
            key, payload, _src = queue.popleft()
            for sub in self._matching(key):
                if sub.endpoint.closed:  # closed by an earlier callback of this message
                    continue
                n += 1
                try:
                    sub.callback(key, payload)
                except Exception:
                    self.errors += 1
                    if self.raise_errors:
                        self.delivered += n
                        raise
                    log.exception("subscriber of %r on endpoint %r failed", key, sub.endpoint.name)
        self.delivered += n
        return n

    def close(self) -> None:
        for ep in list(self._endpoints.values()):
            ep.close()
        self._queue.clear()
