"""Codec: round trips, float32 rounding, and every refusal naming its field."""

from __future__ import annotations

import dataclasses
import math
import struct
import time

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skycell.protocol import codec
from skycell.protocol.codec import SCHEMA_VERSION, TAGS, decode, encode, encoded_size
from skycell.protocol.errors import ProtocolError
from skycell.protocol.messages import (
    MESSAGE_TYPES,
    Action,
    End,
    Join,
    Leave,
    Observation,
    Telemetry,
    Welcome,
)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


TEL_CMAD = Telemetry(3, 100, 750, (123.4, 456.7, 100.0), 50, 168.48)
TEL_MADDPG = Telemetry(3, 100, 750, (123.4, 456.7, 100.0), 50, 168.48, (1.5, 12.3), 40)
OBS = Observation(
    episode=100,
    step=750,
    agent=3,
    pos=(123.4, 456.7, 100.0),
    score=50,
    energy=168.48,
    energy_used=12345.6,
    energy_left=1266000.0,
    alive=True,
    executed=True,
    neighbours=(1, 2, 4, 5, 6, 7),
    audience=(1, 2, 4, 5),
    neighbourhood_score=300,
    score_free=48,
    fairness_free=0.8,
    n_users=400,
    done=False,
)

SAMPLES = [
    Join("a1b2c3", "cmad"),
    Join("a1b2c3", "maddpg", wanted=4),
    Welcome("a1b2c3", 3, 8, 42, "cmad", {"dt": 0.1, "users": [1, 2.5, {"x": "y"}], "z": None}),
    OBS,
    TEL_CMAD,
    TEL_MADDPG,
    Action(3, 100, 750, index=2),
    Action(3, 100, 750, move=(1.25, -2.5, 0.0)),
    Leave(3, "a1b2c3"),
    End(),
    End("killed"),
]


def f32_round(m):
    """What decode(encode(m)) must give: every float rounded to float32 (Welcome exact)."""
    if isinstance(m, Welcome):
        return m

    def r(v):
        if type(v) is float:
            return f32(v)
        if type(v) is tuple:
            return tuple(r(x) for x in v)
        return v

    return dataclasses.replace(m, **{f.name: r(getattr(m, f.name)) for f in dataclasses.fields(m)})


def test_every_type_has_a_tag_and_a_sample():
    assert set(TAGS) == set(MESSAGE_TYPES)
    assert len(set(TAGS.values())) == len(TAGS)
    assert {type(m) for m in SAMPLES} == set(MESSAGE_TYPES)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    data = encode(msg)
    out = decode(data)
    assert type(out) is type(msg)
    assert out == f32_round(msg)
    # the wire form is [tag, version, fields...] in dataclass order
    arr = msgpack.unpackb(data)
    assert arr[0] == TAGS[type(msg)] and arr[1] == SCHEMA_VERSION
    assert len(arr) == 2 + len(dataclasses.fields(msg))
    # decoding is idempotent: a decoded message re-encodes to the same bytes
    assert encode(out) == data
    assert encoded_size(msg) == len(data)


def test_float32_rounding_is_what_receivers_see():
    out = decode(encode(TEL_CMAD))
    assert out.pos[0] == f32(123.4) == float(np.float32(123.4))
    assert out.pos[0] != 123.4 and abs(out.pos[0] - 123.4) < 1e-4
    assert out.energy == f32(168.48)
    # values exact in float32 survive untouched
    assert out.pos[2] == 100.0
    # a large energy keeps float32's 24-bit mantissa: 1/8 J at ~1.27 MJ
    o = decode(encode(OBS))
    assert abs(o.energy_left - 1266000.0) <= 0.125
    # Welcome carries the scenario in float64: exact
    w = decode(encode(SAMPLES[2]))
    assert w.scenario["dt"] == 0.1 and w.scenario["users"] == [1, 2.5, {"x": "y"}]


def test_ints_in_float_fields_and_numpy_values_are_accepted():
    m = Telemetry(np.int64(2), 0, np.int32(5), np.array([1.0, 2.0, 3.0]), 0, 0)
    out = decode(encode(m))
    assert out == Telemetry(2, 0, 5, (1.0, 2.0, 3.0), 0, 0.0)
    assert type(out.energy) is float and type(out.sender) is int
    a = decode(encode(Action(np.int64(1), 0, 0, index=np.int64(6))))
    assert a.index == 6 and type(a.index) is int


def test_sizes():
    # fixed layout: the numbers the report quotes
    assert encoded_size(TEL_CMAD) == 32
    assert encoded_size(TEL_MADDPG) == 42
    assert encoded_size(OBS) == 69


# --------------------------------------------------------------------------------- refusals


def raw(msg) -> list:
    return list(msgpack.unpackb(encode(msg)))


def pack(arr) -> bytes:
    return msgpack.packb(arr, use_single_float=False)


def refused(data: bytes, **kw) -> ProtocolError:
    with pytest.raises(ProtocolError) as ei:
        decode(data, **kw)
    return ei.value


@pytest.mark.parametrize(
    "data",
    [b"", b"\xc1", b"\x93\x01", b"\x94\x04\x01\x02", b"\x91\x04\xff", "not bytes", None],
)
def test_malformed_bytes(data):
    e = refused(data)
    assert e.reason in ("malformed", "arity") and e.kind == "message"


@pytest.mark.parametrize("obj", [7, "hi", {"a": 1}, 1.5, None, True])
def test_not_an_array(obj):
    e = refused(msgpack.packb(obj))
    assert (e.reason, e.kind, e.field) == ("not_array", "message", "bytes")


def test_trailing_bytes_refused():
    assert refused(encode(TEL_CMAD) + b"\x00").reason == "malformed"


@pytest.mark.parametrize("tag", [0, 99, -1, "4", True, None, 4.0])
def test_unknown_tag(tag):
    arr = raw(TEL_CMAD)
    arr[0] = tag
    e = refused(pack(arr))
    assert (e.reason, e.field) == ("unknown_tag", "tag")
    assert repr(tag) in str(e)


@pytest.mark.parametrize("version", [0, 2, SCHEMA_VERSION + 1, "1", None])
def test_wrong_version(version):
    arr = raw(TEL_CMAD)
    arr[1] = version
    e = refused(pack(arr))
    assert (e.reason, e.kind, e.field) == ("version", "Telemetry", "schema_version")
    assert f"got {version!r}" in str(e) and f"supported schema version is {SCHEMA_VERSION}" in str(
        e
    )


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_wrong_arity(msg):
    arr = raw(msg)
    for bad in (arr[:-1], arr + [0]):
        e = refused(pack(bad))
        assert e.reason == "arity" and e.kind == type(msg).__name__ and e.field == "fields"


INT_FIELDS = [
    (m, f.name)
    for m in SAMPLES
    for f in dataclasses.fields(m)
    if type(getattr(m, f.name)) is int and not isinstance(m, Action | Welcome)
]


@pytest.mark.parametrize("msg,name", INT_FIELDS, ids=lambda x: getattr(x, "__name__", str(x)))
def test_bool_is_not_an_int(msg, name):
    names = [f.name for f in dataclasses.fields(msg)]
    arr = raw(msg)
    arr[2 + names.index(name)] = True
    e = refused(pack(arr))
    assert (e.kind, e.field, e.reason) == (type(msg).__name__, name, "type")
    assert "got True" in str(e) and "int" in str(e)


def float_paths(msg):
    """(field name, index inside the field or None) of every float in a message."""
    for f in dataclasses.fields(msg):
        v = getattr(msg, f.name)
        if type(v) is float:
            yield f.name, None
        elif type(v) is tuple:
            for i, x in enumerate(v):
                if type(x) is float:
                    yield f.name, i


FLOAT_CASES = [
    (m, name, i, bad)
    for m in (OBS, TEL_MADDPG, SAMPLES[7])
    for name, i in float_paths(m)
    for bad in (math.nan, math.inf, -math.inf)
]


@pytest.mark.parametrize("msg,name,i,bad", FLOAT_CASES)
def test_nan_and_inf_refused_in_every_float_field(msg, name, i, bad):
    names = [f.name for f in dataclasses.fields(msg)]
    arr = raw(msg)
    j = 2 + names.index(name)
    if i is None:
        arr[j] = bad
    else:
        v = list(arr[j])
        v[i] = bad
        arr[j] = v
    for data in (pack(arr), msgpack.packb(arr, use_single_float=True)):
        e = refused(data)
        assert e.kind == type(msg).__name__
        assert e.field == (name if i is None else f"{name}[{i}]")
        assert e.reason in ("nonfinite", "range")
        assert repr(bad) in str(e)


def test_float_overflowing_float32_is_refused_by_encode():
    m = dataclasses.replace(TEL_CMAD, energy=1e39)
    with pytest.raises(ProtocolError) as ei:
        encode(m)
    assert (ei.value.field, ei.value.reason) == ("energy", "range")
    assert "float32" in str(ei.value)
    with pytest.raises(ProtocolError) as ei:  # NaN encodes, but check=True refuses it
        encode(dataclasses.replace(TEL_CMAD, energy=math.nan), check=True)
    assert (ei.value.field, ei.value.reason) == ("energy", "nonfinite")


@pytest.mark.parametrize(
    "msg,name,value,reason",
    [
        (TEL_CMAD, "sender", -1, "range"),
        (TEL_CMAD, "episode", -1, "range"),
        (TEL_CMAD, "step", -5, "range"),
        (TEL_CMAD, "score", -1, "range"),
        (TEL_CMAD, "energy", -0.5, "range"),
        (TEL_CMAD, "pos", [1.0, 2.0], "type"),
        (TEL_CMAD, "pos", [1.0, 2.0, 3.0, 4.0], "type"),
        (TEL_CMAD, "pos", [1.0, "x", 3.0], "type"),
        (TEL_CMAD, "last_action", [1.0, 2.0, 3.0, 4.0], "type"),
        (TEL_CMAD, "energy", "1.0", "type"),
        (TEL_CMAD, "sender", 2.0, "type"),
        (OBS, "energy_left", -1.0, "range"),
        (OBS, "energy_used", -1.0, "range"),
        (OBS, "fairness_free", 1.5, "range"),
        (OBS, "alive", 1, "type"),
        (OBS, "neighbours", [1, 1], "range"),
        (OBS, "neighbours", [3, 1], "range"),  # itself
        (OBS, "neighbours", [1, -2], "range"),
        (OBS, "audience", [3], "range"),
        (OBS, "score", 401, "range"),  # more than n_users
        (Join("s1", "cmad"), "wanted", -2, "range"),
        (Join("s1", "cmad"), "session", "a/b", "range"),
        (Join("s1", "cmad"), "session", "", "range"),
        (Join("s1", "cmad"), "method", "", "range"),
        (SAMPLES[2], "agent", 8, "range"),  # >= n_agents
        (SAMPLES[2], "scenario", [1, 2], "type"),
        (SAMPLES[2], "n_agents", 0, "range"),
        (Leave(1, "s1"), "session", b"s1", "type"),
        (End(), "reason", 5, "type"),
        (Action(1, 0, 0, 3), "index", 7, "range"),
        (Action(1, 0, 0, 3), "index", -2, "range"),
    ],
)
def test_range_and_type_refusals_name_field_and_value(msg, name, value, reason):
    names = [f.name for f in dataclasses.fields(msg)]
    arr = raw(msg)
    arr[2 + names.index(name)] = value
    e = refused(pack(arr))
    assert e.kind == type(msg).__name__
    assert e.field.startswith(name), (e.field, name)
    assert e.reason == reason
    text = str(e)
    assert type(msg).__name__ in text and name in text and "got" in text and "must" in text


def test_unknown_agent_ids():
    known = {0, 1, 2, 3}
    assert decode(encode(TEL_CMAD), known_agents=known) == f32_round(TEL_CMAD)
    e = refused(encode(dataclasses.replace(TEL_CMAD, sender=9)), known_agents=known)
    assert (e.field, e.reason, e.value) == ("sender", "unknown_agent", 9)
    e = refused(encode(OBS), known_agents={1, 2, 3, 4, 5, 6})
    assert e.field == "neighbours[5]" and e.reason == "unknown_agent"
    e = refused(encode(Action(12, 0, 0, index=1)), known_agents=range(8))
    assert (e.kind, e.field) == ("Action", "agent")
    assert "12" in str(e)


def test_action_needs_exactly_one_of_index_and_move():
    arr = raw(Action(1, 0, 0, index=3))
    arr[6] = [1.0, 2.0, 3.0]  # both
    e = refused(pack(arr))
    assert (e.kind, e.field, e.reason) == ("Action", "index/move", "action") and "both" in str(e)
    e = refused(encode(Action(1, 0, 0)))  # neither
    assert (e.field, e.reason) == ("index/move", "action") and "neither" in str(e)
    e = refused(encode(Action(1, 0, 0, move=(1.0, 2.0))))
    assert e.field == "move" and e.reason == "type"


def test_expect():
    assert decode(encode(TEL_CMAD), expect=Telemetry).sender == 3
    assert decode(encode(TEL_CMAD), expect=(Action, Telemetry)).sender == 3
    e = refused(encode(TEL_CMAD), expect=Action)
    assert (e.kind, e.field, e.reason) == ("Telemetry", "tag", "unexpected")


def test_encode_refuses_non_messages_and_unencodable_fields():
    with pytest.raises(ProtocolError):
        encode({"sender": 1})
    with pytest.raises(ProtocolError) as ei:
        encode(dataclasses.replace(TEL_CMAD, pos=object()))
    assert ei.value.field == "pos"
    encode(TEL_CMAD)  # the thread's packer still works after a failure


# ----------------------------------------------------------------- fast path == slow path

finite = st.floats(allow_nan=False, allow_infinity=False, width=32)
nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False, width=32)
ids = st.integers(0, 50)
nat = st.integers(0, 2**40)
vec3 = st.tuples(finite, finite, finite)


@st.composite
def observations(draw):
    agent = draw(ids)
    others = st.lists(ids.filter(lambda x: x != agent), max_size=8, unique=True).map(tuple)
    n_users = draw(st.integers(0, 10_000))
    return Observation(
        episode=draw(nat),
        step=draw(nat),
        agent=agent,
        pos=draw(vec3),
        score=draw(st.integers(0, n_users)),
        energy=draw(nonneg),
        energy_used=draw(nonneg),
        energy_left=draw(nonneg),
        alive=draw(st.booleans()),
        executed=draw(st.booleans()),
        neighbours=draw(others),
        audience=draw(others),
        neighbourhood_score=draw(nat),
        score_free=draw(st.integers(0, n_users)),
        fairness_free=draw(st.floats(0.0, 1.0, width=32)),
        n_users=n_users,
        done=draw(st.booleans()),
    )


telemetries = st.builds(
    Telemetry,
    sender=ids,
    episode=nat,
    step=nat,
    pos=vec3,
    score=nat,
    energy=nonneg,
    last_action=st.lists(finite, max_size=3).map(tuple),
    score_free=nat,
)
actions = st.one_of(
    st.builds(Action, agent=ids, episode=nat, step=nat, index=st.integers(0, 6)),
    st.builds(Action, agent=ids, episode=nat, step=nat, move=vec3),
)
text = st.text(min_size=1, max_size=20)
sessions = st.from_regex(r"[A-Za-z0-9_.\-]{1,64}", fullmatch=True)
plain = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**63 - 1) | st.floats() | st.text(),
    lambda c: st.lists(c, max_size=3) | st.dictionaries(st.text(max_size=5), c, max_size=3),
    max_leaves=10,
)
messages = st.one_of(
    telemetries,
    observations(),
    actions,
    st.builds(Join, session=sessions, method=text, wanted=st.integers(-1, 100)),
    st.builds(
        lambda s, a, extra, seed, m, sc: Welcome(s, a, a + 1 + extra, seed, m, sc),
        sessions,
        ids,
        st.integers(0, 10),
        nat,
        text,
        st.dictionaries(st.text(max_size=8), plain, max_size=4),
    ),
    st.builds(Leave, agent=ids, session=sessions),
    st.builds(End, reason=st.text(max_size=50)),
)


def _eq_nan(a, b) -> bool:
    """Equality where NaN equals NaN (a scenario may hold one)."""
    return msgpack.packb(a, default=repr) == msgpack.packb(b, default=repr)


@settings(max_examples=300, deadline=None)
@given(messages)
def test_property_round_trip(msg):
    data = encode(msg, check=True)
    out = decode(data)
    assert _eq_nan(out, msg) if isinstance(msg, Welcome) else out == msg  # float32 values
    assert encode(out) == data


@settings(max_examples=300, deadline=None)
@given(messages, st.data())
def test_property_fast_path_agrees_with_field_checkers(msg, data):
    """The generated fast check accepts only what the per-field checkers accept, unchanged."""
    arr = list(msgpack.unpackb(encode(msg), use_list=False))
    names = [f.name for f in dataclasses.fields(msg)]
    i = data.draw(st.integers(0, len(names) - 1))
    arr[2 + i] = data.draw(
        st.one_of(
            st.just(arr[2 + i]),
            st.integers(-3, 3),
            st.booleans(),
            st.floats(),
            st.none(),
            st.text(max_size=3),
            st.tuples(st.floats(), st.floats(), st.floats()),
            st.lists(st.integers(-2, 60), max_size=4).map(tuple),
        )
    )
    arr = tuple(arr)
    spec = codec._BY_TAG[arr[0]]
    known = data.draw(st.none() | st.just(range(40)))
    try:
        slow = codec._thorough(spec, pack(list(arr)), arr, known)
    except ProtocolError:
        slow = None
    fast = spec.fast(arr, known) if spec.fast is not None else None
    if fast is not None:
        assert slow is not None and fast == slow


def test_a_valid_message_costs_microseconds_not_tens():
    """codec.py promises a few microseconds a message, because its per-type field tables and
    generated checks are built once at import; that is what lets one hub take 10^4 messages
    a second. Measured here: about 1 us to encode, 2-5 us to decode (the per-field checkers
    alone, 4-9 us). The bound leaves room for a loaded machine and still fails if the tables
    were rebuilt per message (about 1 ms) or a check grew a hundredfold."""
    n = 2000
    for msg in (TEL_CMAD, OBS):
        data = encode(msg)
        best_enc = best_dec = math.inf
        for _ in range(5):  # best of 5: a scheduler hiccup must not fail the test
            t0 = time.perf_counter()
            for _ in range(n):
                encode(msg)
            t1 = time.perf_counter()
            for _ in range(n):
                decode(data)
            t2 = time.perf_counter()
            best_enc = min(best_enc, (t1 - t0) / n)
            best_dec = min(best_dec, (t2 - t1) / n)
        name = type(msg).__name__
        assert best_enc < 40e-6, f"{name}: encode {best_enc * 1e6:.1f} us"
        assert best_dec < 40e-6, f"{name}: decode {best_dec * 1e6:.1f} us"
