"""RejectLog: a malformed message is counted and logged, never raised, and floods are muted."""

from __future__ import annotations

import logging

import msgpack

from skycell.protocol.codec import encode
from skycell.protocol.errors import ProtocolError
from skycell.protocol.messages import Action, Telemetry
from skycell.protocol.rejects import RejectLog

GOOD = encode(Telemetry(1, 0, 0, (1.0, 2.0, 3.0), 4, 5.0))
BAD = {
    ("message", "malformed"): b"\xc1",
    ("message", "not_array"): msgpack.packb({"a": 1}),
    ("message", "unknown_tag"): msgpack.packb([99, 1]),
    ("Telemetry", "version"): msgpack.packb([4, 7, 1, 0, 0, [1.0, 2.0, 3.0], 4, 5.0, [], 0]),
    ("Telemetry", "arity"): msgpack.packb([4, 1, 1, 0, 0]),
    ("Telemetry", "type"): msgpack.packb([4, 1, True, 0, 0, [1.0, 2.0, 3.0], 4, 5.0, [], 0]),
    ("Telemetry", "nonfinite"): msgpack.packb(
        [4, 1, 1, 0, 0, [1.0, float("nan"), 3.0], 4, 5.0, [], 0]
    ),
    ("Telemetry", "unknown_agent"): encode(Telemetry(9, 0, 0, (1.0, 2.0, 3.0), 4, 5.0)),
    ("Action", "action"): encode(Action(1, 0, 0)),
}


def test_safe_decode_counts_instead_of_raising(caplog):
    rl = RejectLog()
    assert rl.safe_decode(GOOD, known_agents={0, 1}) == Telemetry(1, 0, 0, (1.0, 2.0, 3.0), 4, 5.0)
    with caplog.at_level(logging.WARNING, logger="skycell.protocol"):
        for data in BAD.values():
            assert rl.safe_decode(data, known_agents={0, 1}, source="sc/t/0") is None
    assert rl.total == len(BAD)
    assert rl.counts() == {k: 1 for k in BAD}
    assert len(caplog.records) == len(BAD)
    assert "sc/t/0" in caplog.records[0].getMessage()
    assert "Telemetry.pos[1]" in caplog.records[6].getMessage()


def test_flood_is_rate_limited():
    now = [0.0]
    rl = RejectLog(burst=3, interval_s=10.0, clock=lambda: now[0])
    for _ in range(1000):
        rl.safe_decode(b"\xc1")
    assert rl.total == 1000 and rl.counts() == {("message", "malformed"): 1000}
    assert rl.logged == 3
    now[0] = 11.0
    rl.safe_decode(b"\xc1")
    assert rl.logged == 4  # one line per interval, reporting the suppressed ones
    rl.safe_decode(msgpack.packb(5))  # another cause has its own budget
    assert rl.logged == 5


def test_protocol_error_fields():
    e = ProtocolError("Telemetry", "energy", "got nan; must be finite", reason="nonfinite")
    assert str(e) == "Telemetry.energy: got nan; must be finite"
    assert isinstance(e, ValueError) and e.reason == "nonfinite"
