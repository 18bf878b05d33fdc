"""The Zenoh transport: the same `Transport` interface as the in-process bus, over real sessions.

Zenoh runs subscriber callbacks on its own threads. Hub and agent state machines are not thread
safe, so a callback here does nothing but put ``(handler, key, payload, attachment)`` on one
queue; the process's single main thread drains that queue with :meth:`ZenohBus.pump`, which is
where the handlers run. That is the same contract as `LocalBus.pump`: callbacks run only inside
``pump``, on the caller's thread, in arrival order.

Sessions are configured explicitly (docs/ZENOH.md, "Topology"): multicast scouting off, explicit
listen/connect endpoints, the lease (``transport/link/tx/lease``) taken from
`SwarmConfig.lease_s`, so a frozen process is dropped within one lease and a killed one at once
(its TCP connection resets). Peer mode on loopback by default: every agent listens on its own
ephemeral port, connects to the hub, and learns the other agents' locators by gossip, so each
agent-to-agent link is its own TCP connection (which is what lets a test hold the overhead
accounting against the kernel's counters). Client mode against a router-mode hub is the compose
topology.

A secure swarm (the default of `skycell up`) adds mutual TLS and access control to the same
configuration (protocol/security.py), and a patient `open_timeout` (`TLS_OPEN_TIMEOUT_MS`: a
link's attempt keeps its place in a TLS listener's queue under an outsider's connection churn);
nothing else here changes.

Publishers are declared once per key with ``express=True`` (no batching: one put, one frame, as
the wire-byte model assumes) and the default encoding (a custom encoding string would cost its
length on every put).
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections.abc import Callable, Iterable
from typing import Any

import zenoh

from skycell.protocol.codec import max_size
from skycell.protocol.messages import Welcome

log = logging.getLogger("skycell.protocol.zenoh")

Callback = Callable[[str, bytes], None]
SampleCallback = Callable[[str, bytes, bytes | None], None]
LiveCallback = Callable[[str, bool], None]

_WAKE = object()


# How long a put waits for room in a link's transmit queue before Zenoh drops it. Zenoh's
# default, 1 ms, is shorter than a scheduler time slice: its queue holds two batches per
# priority, every express put is a batch of its own, so a burst of puts (a step's telemetry,
# or a router forwarding it) drops messages whenever the thread that drains the queue is off
# the CPU for a millisecond. Measured with the router-mode hub (4 agents, 82 steps, all on one
# core): 1 ms lost a telemetry message or an action in 3 runs of 4, 100 ms in none of 8
# (tests/test_zenoh_congestion.py). A dropped message costs a whole deadline and makes the run
# differ from the in-process one.
DROP_WAIT_US = 100_000

# How long one attempt to open a link may take before Zenoh gives it up and tries again
# (`transport/unicast/open_timeout`, Zenoh's default 10 s), on secure sessions. Zenoh's TLS
# listener pauses its whole accept loop for 100 ms after every failed handshake (zenoh
# 1.10.2, io/zenoh-links/zenoh-link-tls/src/unicast.rs `accept_task`; a compile-time
# constant, eclipse-zenoh/zenoh#2685), so an outsider's plain connect-and-close at more than
# ten a second queues every member's handshake behind its own. An attempt given up at 10 s
# starts again at the back of that queue; one that waits keeps its place. Measured on
# loopback, 20 connects a second for 20 s: a member's link 37 s with 10 s, 16-17 s with 60 s
# (docs/ZENOH.md, "Security"; docs/BENCHMARKS.md, "Connection churn").
TLS_OPEN_TIMEOUT_MS = 60_000

# What a session's links reassemble at most (`transport/link/rx/max_message_size`, Zenoh's
# default 1 GiB). Zenoh splits a message longer than a batch (64 KiB) into fragments and
# reassembles all of it before any callback, so the codec's size check (protocol/codec.py)
# comes only after the whole message is in memory: 10 MB puts left about 40 MB resident. A
# message whose fragments pass this bound is dropped by Zenoh as they arrive
# (zenoh-transport's `DefragBuffer::push`: "buffer full", the link stays up), so no more than
# the bound is ever held for one. The bound is the largest legal payload the session can be
# sent plus `RX_MARGIN_BYTES` for the key, the attachment and Zenoh's own headers: an agent's
# is the largest Welcome (`codec.max_size`, about 1 MiB, its scenario), the hub's the largest
# report of its run (`reports.report_max_bytes`), whichever is larger. Shared memory is off
# (`transport/shared_memory/enabled`, on by default in the wheel): between two sessions of
# one host Zenoh otherwise hands over any put of more than 3 KB as a segment of the sender's
# shared-memory pool, which is never fragmented, so the bound did not apply there (measured:
# 10 MB puts reached the hub's callbacks whole with the bound at 100 kB, over TCP and TLS).
RX_MARGIN_BYTES = 4096


def rx_max_message_size(largest_payload: int | None = None) -> int:
    """`transport/link/rx/max_message_size` for a session whose largest legal payload is
    `largest_payload` bytes (None: the largest Welcome, what an agent is sent)."""
    welcome = max_size(Welcome)
    return max(welcome, int(largest_payload or 0)) + RX_MARGIN_BYTES


def zenoh_config(
    mode: str = "peer",
    listen: Iterable[str] | None = None,
    connect: Iterable[str] | None = None,
    lease_s: float = 1.0,
    *,
    connect_timeout_ms: int | None = None,
    gossip: bool = True,
    security: dict[str, Any] | None = None,
    max_message_bytes: int | None = None,
) -> zenoh.Config:
    """An explicit session configuration: no multicast scouting, the endpoints given, the
    transport lease from the swarm's `lease_s` (Zenoh's keep-alive is a quarter of it).

    `security` (protocol/security.session_security) adds mutual TLS
    (`transport/link/tls`), the access control rules (`access_control`) and a patient
    `open_timeout` (`TLS_OPEN_TIMEOUT_MS`); the endpoints are then tls/ ones.

    Every session reassembles at most `rx_max_message_size(max_message_bytes)` bytes of one
    message (`RX_MARGIN_BYTES` above the largest legal payload; None: a Welcome's): Zenoh
    drops a longer one before it is whole. Shared memory is off, which would bypass it."""
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"zenoh mode must be peer, client or router, got {mode!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("scouting/gossip/enabled", "true" if gossip else "false")
    if listen is not None:
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect is not None:
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if connect_timeout_ms is not None:
        cfg.insert_json5("connect/timeout_ms", str(int(connect_timeout_ms)))
    cfg.insert_json5("transport/link/tx/lease", str(max(100, int(round(lease_s * 1000)))))
    cfg.insert_json5(
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(DROP_WAIT_US)
    )
    cfg.insert_json5(
        "transport/link/rx/max_message_size", str(rx_max_message_size(max_message_bytes))
    )
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    if security is not None:
        cfg.insert_json5("transport/link/tls", json.dumps(security["tls"]))
        cfg.insert_json5("transport/unicast/open_timeout", str(TLS_OPEN_TIMEOUT_MS))
        cfg.insert_json5("access_control", json.dumps(security["access_control"]))
    return cfg


class ZenohBus:
    """One Zenoh session behind the `Transport` interface, plus what the processes need around
    it: publish with an attachment, subscribe with the attachment, liveliness tokens and
    watches, publisher matching (to know a subscriber is reachable before step 0)."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self.zid = str(session.info.zid())
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self._pubs: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._tokens: dict[str, Any] = {}
        self.closed = False
        self.published = 0
        self.received = 0

    @classmethod
    def open(cls, cfg: zenoh.Config, retry_s: float = 0.0) -> ZenohBus:
        """Open a session; with `retry_s`, keep trying that long (a client whose router is not
        up yet fails at once)."""
        t_end = time.monotonic() + retry_s
        while True:
            try:
                return cls(zenoh.open(cfg))
            except Exception as exc:  # noqa: BLE001 - zenoh raises ZError
                if time.monotonic() >= t_end:
                    raise
                log.info("zenoh open failed (%s); retrying", exc)
                time.sleep(0.25)

    # ---- Transport ----------------------------------------------------------------------
    def publisher(self, key: str) -> Any:
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = self.session.declare_publisher(key, express=True)
        return pub

    def publish(self, key: str, payload: bytes, attachment: bytes | None = None) -> None:
        if self.closed:
            return
        pub = self._pubs.get(key) or self.publisher(key)
        if attachment is None:
            pub.put(payload)
        else:
            pub.put(payload, attachment=attachment)
        self.published += 1

    def subscribe(self, key: str, callback: Callback) -> None:
        """`callback(key, payload)` runs on the thread that calls `pump`."""
        self.subscribe_sample(key, lambda k, p, _a: callback(k, p))

    def subscribe_sample(self, key: str, callback: SampleCallback) -> None:
        """`callback(key, payload, attachment or None)`, run inside `pump`."""
        put = self.queue.put

        if "*" in key or "$" in key:

            def on_sample(s: zenoh.Sample) -> None:
                att = s.attachment
                put(
                    (
                        callback,
                        str(s.key_expr),
                        s.payload.to_bytes(),
                        att.to_bytes() if att is not None else None,
                    )
                )

        else:  # an exact key: every sample comes on it, no need to convert the sample's

            def on_sample(s: zenoh.Sample) -> None:
                att = s.attachment
                put((callback, key, s.payload.to_bytes(), None if att is None else att.to_bytes()))

        self._subs.append(self.session.declare_subscriber(key, on_sample))

    # ---- liveliness ---------------------------------------------------------------------
    def declare_token(self, key: str) -> None:
        if key not in self._tokens:
            self._tokens[key] = self.session.liveliness().declare_token(key)

    def undeclare_token(self, key: str) -> None:
        tok = self._tokens.pop(key, None)
        if tok is not None:
            try:
                tok.undeclare()
            except Exception:  # noqa: BLE001 - closing anyway
                pass

    def watch_liveliness(self, key: str, callback: LiveCallback, history: bool = True) -> None:
        """`callback(key, alive)` inside `pump` whenever a token under `key` appears or goes
        (with `history`, the tokens already alive are reported first)."""
        put = self.queue.put

        def on_sample(s: zenoh.Sample) -> None:
            put((_live, str(s.key_expr), s.kind == zenoh.SampleKind.PUT, callback))

        self._subs.append(
            self.session.liveliness().declare_subscriber(key, on_sample, history=history)
        )

    def alive_tokens(self, key: str, timeout_s: float = 1.0) -> list[str]:
        """The keys of the liveliness tokens alive under `key` now (a blocking query)."""
        out = []
        for reply in self.session.liveliness().get(key, timeout=timeout_s):
            if reply.ok is not None:
                out.append(str(reply.ok.key_expr))
        return out

    def matching(self, key: str) -> bool:
        """Whether a subscriber for `key` is known to this session (reachable)."""
        return bool(self.publisher(key).matching_status.matching)

    def peers(self) -> list[str]:
        return [str(z) for z in self.session.info.peers_zid()]

    def routers(self) -> list[str]:
        return [str(z) for z in self.session.info.routers_zid()]

    # ---- the main thread's side ---------------------------------------------------------
    def post(self, fn: Callable[..., None], *args: Any) -> None:
        """Run `fn(*args)` on the pumping thread (thread- and signal-safe)."""
        self.queue.put((_call, fn, args, None))

    def wake(self) -> None:
        self.queue.put(_WAKE)

    def pump(self, timeout: float | None = 0.0) -> int:
        """Run the handlers of everything queued; wait up to `timeout` seconds for the first
        item (0: do not wait, None: wait for ever). Returns the number of items handled."""
        q = self.queue
        try:
            if timeout is None:
                item = q.get()
            elif timeout <= 0:
                item = q.get_nowait()
            else:
                item = q.get(timeout=timeout)
        except queue.Empty:
            return 0
        n = 0
        while True:
            if item is not _WAKE:
                n += 1
                self.received += 1
                fn, a, b, c = item
                if fn is _live:
                    c(a, b)
                elif fn is _call:
                    a(*b)
                else:
                    fn(a, b, c)
            try:
                item = q.get_nowait()
            except queue.Empty:
                return n

    def close(self) -> None:
        """Undeclare everything and close the session; closing twice is harmless."""
        if self.closed:
            return
        self.closed = True
        for key in list(self._tokens):
            self.undeclare_token(key)
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 - a session closing on exit may already be gone
            log.debug("zenoh session close failed", exc_info=True)


def _live(*_a: Any) -> None:  # marker: liveliness item
    raise AssertionError


def _call(*_a: Any) -> None:  # marker: posted call
    raise AssertionError
