"""LocalBus: deterministic FIFO delivery to matching subscribers only, byte counts per key."""

from __future__ import annotations

import pytest

from skycell.protocol.accounting import wire_bytes
from skycell.protocol.bus import LocalBus, Transport, key_matches


def test_delivery_matches_and_fifo():
    bus = LocalBus()
    hub, a0, a1 = bus.endpoint("hub"), bus.endpoint("a0"), bus.endpoint("a1")
    assert isinstance(hub, Transport)
    got: dict[str, list] = {"hub": [], "a0": [], "a1": []}
    hub.subscribe("sc/a/**", lambda k, b: got["hub"].append((k, b)))
    a0.subscribe("sc/o/0", lambda k, b: got["a0"].append((k, b)))
    a1.subscribe("sc/o/1", lambda k, b: got["a1"].append((k, b)))
    hub.publish("sc/o/1", b"x1")
    hub.publish("sc/o/0", b"x0")
    hub.publish("sc/o/10", b"nobody")  # no prefix confusion: sc/o/1 is not sc/o/10
    a1.publish("sc/a/1", b"act1")
    a0.publish("sc/a/0", b"act0")
    assert got == {"hub": [], "a0": [], "a1": []}  # nothing before pump
    assert bus.pending == 5
    assert bus.pump() == 4
    assert got["a0"] == [("sc/o/0", b"x0")]
    assert got["a1"] == [("sc/o/1", b"x1")]
    assert got["hub"] == [("sc/a/1", b"act1"), ("sc/a/0", b"act0")]  # FIFO, not sorted
    assert bus.pump() == 0


def test_callbacks_publishing_during_pump_are_delivered_in_order():
    bus = LocalBus()
    a, b = bus.endpoint("a"), bus.endpoint("b")
    seen = []
    a.subscribe("p", lambda k, d: (seen.append(d), b.publish("q", d + b"!")))
    b.subscribe("q", lambda k, d: seen.append(d))
    a.publish("p", b"1")
    a.publish("p", b"2")
    assert bus.pump() == 4
    assert seen == [b"1", b"2", b"1!", b"2!"]


def test_wildcards():
    assert key_matches("sc/**", "sc") and key_matches("sc/**", "sc/a/1")
    assert not key_matches("sc/**", "scx/a") and not key_matches("sc/a", "sc/a/1")
    assert key_matches("**", "anything/at/all")
    bus = LocalBus()
    e = bus.endpoint("e")
    with pytest.raises(ValueError):
        e.subscribe("sc/*/1", lambda k, b: None)
    with pytest.raises(ValueError):
        e.publish("sc/**", b"")
    with pytest.raises(TypeError):
        e.publish("sc/x", "text")


def test_byte_counts_per_key_and_per_endpoint():
    bus = LocalBus()
    a, b = bus.endpoint("a"), bus.endpoint("b")
    a.publish("sc/t/1", b"12345")
    a.publish("sc/t/1", bytearray(b"123"))
    b.publish("sc/t/0", b"x" * 200)
    assert bus.bytes_published == {"sc/t/1": 8, "sc/t/0": 200}
    assert bus.messages_published == {"sc/t/1": 2, "sc/t/0": 1}
    assert bus.wire_bytes_published["sc/t/0"] == wire_bytes(200, "sc/t/0")
    assert a.bytes_published == {"sc/t/1": 8} and b.bytes_published == {"sc/t/0": 200}
    with pytest.raises(ValueError):
        bus.endpoint("a")


def test_close_stops_delivery_and_publishing():
    bus = LocalBus()
    a, b = bus.endpoint("a"), bus.endpoint("b")
    got = []
    b.subscribe("k", lambda k, d: got.append(d))
    a.publish("k", b"1")
    b.close()
    assert bus.pump() == 0 and got == []
    with pytest.raises(RuntimeError):
        b.publish("k", b"x")
    b.close()  # twice is fine


def test_callback_errors():
    bus = LocalBus()
    e = bus.endpoint("e")
    got = []

    def boom(k, d):
        raise RuntimeError("boom")

    e.subscribe("k", boom)
    e.subscribe("k", lambda k, d: got.append(d))
    e.publish("k", b"1")
    with pytest.raises(RuntimeError):
        bus.pump()
    quiet = LocalBus(raise_errors=False)
    q = quiet.endpoint("q")
    q.subscribe("k", boom)
    q.subscribe("k", lambda k, d: got.append(d))
    q.publish("k", b"2")
    assert quiet.pump() == 2 and got == [b"2"] and quiet.errors == 1


def test_pump_limit_guards_loops():
    bus = LocalBus()
    e = bus.endpoint("e")
    e.subscribe("ping", lambda k, d: e.publish("ping", d))
    e.publish("ping", b"")
    assert bus.pump(limit=50) == 50 and bus.pending == 1
