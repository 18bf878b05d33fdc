"""msgpack encoding of the protocol messages, and the validation every received message passes.

Wire form: one msgpack array ``[tag, schema_version, field1, field2, ...]`` with the fields in
dataclass order. No field names and small-int tags, because telemetry bytes are the control
overhead the paper measures and every byte of it is counted (see `accounting.py`); a CMAD
telemetry message is about 33 bytes.

Floats go out as float32 (msgpack ``use_single_float``): 5 bytes instead of 9. The consequence
is that a decoded float is the float32 rounding of what was sent (a position of 123.456 m comes
back as 123.45600128173828; an energy of 1.2e6 J is kept to 1/8 J), and
``decode(encode(m)) == m`` holds only for values already representable in float32. Both
transports (Zenoh and the in-process bus) carry these same bytes, so every receiver sees the
same rounded values and trajectories stay identical between them. `Welcome` is the exception:
it carries the scenario, whose values must arrive exactly, so it is sent in float64 (tuples
inside the scenario come back as lists, as from any JSON-like format).

Decoding trusts nothing: it checks that the bytes are msgpack, an array, of a known tag and the
supported schema version, with the right number of fields, each of the right type (an int is
never a bool; tuples of the right length; floats finite) and range (ids, steps, energies,
scores, action choice), and refuses with one `ProtocolError` naming message, field, value and
what is allowed. Per-type field tables are built once at import so the 10^4 messages a second
of a large swarm cost a few microseconds each.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Container
from dataclasses import dataclass, fields
from operator import attrgetter
from typing import Any

import msgpack

from .keys import SESSION_RE
from .messages import (
    SCHEMA_VERSION,
    Action,
    End,
    Join,
    Leave,
    Observation,
    Telemetry,
    Welcome,
)
from .protocol_error import ProtocolError

__all__ = [
    "SCHEMA_VERSION",
    "TAGS",
    "N_ACTIONS",
    "MAX_LAST_ACTION",
    "encode",
    "decode",
    "encoded_size",
    "max_size",
    "MAX_AGENTS",
    "ProtocolError",
]

N_ACTIONS = 7  # the discrete moves 0..6 (docs/MODEL.md, Kinematics)
MAX_LAST_ACTION = 3  # the longest continuous action any method reports in telemetry
MAX_TEXT = 256  # free-text fields (method, End.reason) are short; a bigger one is garbage
MAX_AGENTS = 1000  # the most UAVs a world allows (hub/config.py UAVConfig): ids below this
MAX_SCENARIO_BYTES = 1 << 20  # a Welcome's scenario mapping: a few KB in practice

# The tags are part of the wire format: never renumber, only append.
TAGS: dict[type, int] = {
    Join: 1,
    Welcome: 2,
    Observation: 3,
    Telemetry: 4,
    Action: 5,
    Leave: 6,
    End: 7,
}

Known = Container[int] | None
Check = Callable[[str, str, Any, Known], Any]

# Each checker carries `fast`: a Python expression template over `{v}` that is true exactly when
# the checker would return `v` unchanged. `_build` joins them into one generated function per
# message type, so a valid message is accepted in a single expression and only a suspect one
# goes through the per-field checkers, which then say precisely what is wrong.
_FAST_ATTR = "fast"


def _fast(check: Check, template: str, size: Callable[[int], int] | int = 9) -> Check:
    """`template` as above; `size` the most bytes any value this checker accepts can take in
    msgpack (a constant, or a function of the swarm's agent count), so `max_size` can refuse an
    oversized payload before msgpack reads it. 9 is the widest int or float (uint64, float64)."""
    check.fast = template  # type: ignore[attr-defined]
    check.size = size if callable(size) else (lambda _n, _s=size: _s)  # type: ignore[attr-defined]
    return check


_ARRAY_HEAD = 5  # the widest msgpack array header (array32); a legal sender may use any width
_STR_HEAD = 5


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


def _fail(t: str, f: str, v: Any, allowed: str, reason: str) -> ProtocolError:
    return ProtocolError(t, f, f"got {_show(v)}; {allowed}", reason=reason, value=v)


# ---------------------------------------------------------------------------------------------
# Field checkers: (message type name, field name, raw value, known agents) -> decoded value.


def _int_ge(lo: int) -> Check:
    allowed = f"must be an int >= {lo}"

    def check(t: str, f: str, v: Any, known: Known) -> int:
        if type(v) is not int:
            raise _fail(t, f, v, allowed, "type")
        if v < lo:
            raise _fail(t, f, v, allowed, "range")
        return v

    return _fast(check, f"(type({{v}}) is int and {{v}} >= {lo})")


_nonneg_int = _int_ge(0)


def _agent(t: str, f: str, v: Any, known: Known) -> int:
    if type(v) is not int:
        raise _fail(t, f, v, "must be an agent id (int >= 0)", "type")
    if v < 0:
        raise _fail(t, f, v, "must be an agent id (int >= 0)", "range")
    if known is not None and v not in known:
        raise _fail(t, f, v, "not a known agent id", "unknown_agent")
    return v


_fast(_agent, "(type({v}) is int and {v} >= 0 and (known is None or {v} in known))")


def _bool(t: str, f: str, v: Any, known: Known) -> bool:
    if type(v) is not bool:
        raise _fail(t, f, v, "must be a bool", "type")
    return v


_fast(_bool, "(type({v}) is bool)", 1)


def _float(t: str, f: str, v: Any, allowed: str = "must be a finite float") -> float:
    tv = type(v)
    if tv is float:
        if v - v != 0.0:  # NaN and +-inf, without a function call
            raise _fail(t, f, v, allowed, "nonfinite")
        return v
    if tv is int:  # a sender may write 0 for 0.0; msgpack then sends an int
        return float(v)
    raise _fail(t, f, v, allowed, "type")


def _any_float(t: str, f: str, v: Any, known: Known) -> float:
    return _float(t, f, v)


_fast(_any_float, "(type({v}) is float and {v} - {v} == 0.0)")


def _nonneg_float(t: str, f: str, v: Any, known: Known) -> float:
    x = _float(t, f, v, "must be a finite float >= 0")
    if x < 0.0:
        raise _fail(t, f, v, "must be a finite float >= 0", "range")
    return x


_fast(_nonneg_float, "(type({v}) is float and 0.0 <= {v} < _INF)")


def _unit_float(t: str, f: str, v: Any, known: Known) -> float:
    x = _float(t, f, v, "must be a finite float in [0, 1]")
    if not 0.0 <= x <= 1.0:
        raise _fail(t, f, v, "must be a finite float in [0, 1]", "range")
    return x


_fast(_unit_float, "(type({v}) is float and 0.0 <= {v} <= 1.0)")


def _vec3(t: str, f: str, v: Any, known: Known) -> tuple[float, float, float]:
    if type(v) is not tuple or len(v) != 3:
        raise _fail(t, f, v, "must be an array of 3 finite floats", "type")
    a, b, c = v
    if type(a) is float and type(b) is float and type(c) is float and a - a + b - b + c - c == 0.0:
        return v
    return (
        _float(t, f"{f}[0]", a),
        _float(t, f"{f}[1]", b),
        _float(t, f"{f}[2]", c),
    )


_VEC3_FAST = (
    "(type({v}) is tuple and len({v}) == 3 and type({v}[0]) is float and type({v}[1]) is float"
    " and type({v}[2]) is float and {v}[0] - {v}[0] + {v}[1] - {v}[1] + {v}[2] - {v}[2] == 0.0)"
)
_fast(_vec3, _VEC3_FAST, _ARRAY_HEAD + 3 * 9)


def _opt_vec3(t: str, f: str, v: Any, known: Known) -> tuple[float, float, float] | None:
    return None if v is None else _vec3(t, f, v, known)


_fast(_opt_vec3, "({v} is None or " + _VEC3_FAST + ")", _ARRAY_HEAD + 3 * 9)


def _floats_ok(v: tuple) -> bool:
    for x in v:
        if type(x) is not float or x - x != 0.0:
            return False
    return True


def _floats_upto(n: int) -> Check:
    allowed = f"must be an array of at most {n} finite floats"

    def check(t: str, f: str, v: Any, known: Known) -> tuple[float, ...]:
        if type(v) is not tuple or len(v) > n:
            raise _fail(t, f, v, allowed, "type")
        return tuple(_float(t, f"{f}[{i}]", x) for i, x in enumerate(v))

    return _fast(
        check,
        f"(type({{v}}) is tuple and (not {{v}} or (len({{v}}) <= {n} and _floats_ok({{v}}))))",
        _ARRAY_HEAD + 9 * n,
    )


def _agent_ids(t: str, f: str, v: Any, known: Known) -> tuple[int, ...]:
    if type(v) is not tuple:
        raise _fail(t, f, v, "must be an array of agent ids", "type")
    for i, x in enumerate(v):
        _agent(t, f"{f}[{i}]", x, known)
    if len(set(v)) != len(v):
        raise _fail(t, f, v, "agent ids must be distinct", "range")
    return v


def _ids_ok(v: tuple, known: Known) -> bool:
    for x in v:
        if type(x) is not int or x < 0 or (known is not None and x not in known):
            return False
    return len(set(v)) == len(v)


_fast(_agent_ids, "(type({v}) is tuple and _ids_ok({v}, known))", lambda n: _ARRAY_HEAD + 9 * n)


def _text(max_len: int, empty: bool) -> Check:
    allowed = f"must be a string of {0 if empty else 1}..{max_len} characters"

    def check(t: str, f: str, v: Any, known: Known) -> str:
        if type(v) is not str:
            raise _fail(t, f, v, allowed, "type")
        if len(v) > max_len or (not empty and not v):
            raise _fail(t, f, v, allowed, "range")
        return v

    return _fast(
        check,
        f"(type({{v}}) is str and {0 if empty else 1} <= len({{v}}) <= {max_len})",
        _STR_HEAD + 4 * max_len,  # UTF-8: at most 4 bytes a character
    )


def _session(t: str, f: str, v: Any, known: Known) -> str:
    allowed = f"must be a session id matching {SESSION_RE.pattern}"
    if type(v) is not str:
        raise _fail(t, f, v, allowed, "type")
    if SESSION_RE.fullmatch(v) is None:
        raise _fail(t, f, v, allowed, "range")
    return v


_fast(_session, "(type({v}) is str and _session_match({v}) is not None)", _STR_HEAD + 64)


def _plain(v: Any, depth: int = 0) -> bool:
    """True for the JSON-like values a scenario is made of."""
    if v is None or type(v) in (bool, int, float, str):
        return True
    if depth > 32:
        return False
    if type(v) is list:
        return all(_plain(x, depth + 1) for x in v)
    if type(v) is dict:
        return all(type(k) is str and _plain(x, depth + 1) for k, x in v.items())
    return False


def _scenario(t: str, f: str, v: Any, known: Known) -> dict:
    if type(v) is not dict or not _plain(v):
        raise _fail(t, f, v, "must be a map of str keys to plain values", "type")
    return v


_fast(_scenario, "False", MAX_SCENARIO_BYTES)  # rare (one per join): the thorough path


# ---------------------------------------------------------------------------------------------
# Cross-field checks, after every field passed on its own.


def _post_welcome(m: Welcome, known: Known) -> None:
    if m.agent >= m.n_agents:
        raise _fail("Welcome", "agent", m.agent, f"must be < n_agents = {m.n_agents}", "range")


def _post_observation(m: Observation, known: Known) -> None:
    if m.score > m.n_users:
        raise _fail("Observation", "score", m.score, f"must be <= n_users = {m.n_users}", "range")
    if m.score_free > m.n_users:
        raise _fail(
            "Observation", "score_free", m.score_free, f"must be <= n_users = {m.n_users}", "range"
        )
    for name in ("neighbours", "audience"):
        ids = getattr(m, name)
        if m.agent in ids:
            raise _fail("Observation", name, ids, f"must not hold the agent {m.agent}", "range")


def _action_index(t: str, f: str, v: Any, known: Known) -> int:
    allowed = f"must be an int in 0..{N_ACTIONS - 1}, or -1 when a move is given"
    if type(v) is not int:
        raise _fail(t, f, v, allowed, "type")
    if not -1 <= v < N_ACTIONS:
        raise _fail(t, f, v, allowed, "range")
    return v


_fast(_action_index, f"(type({{v}}) is int and -1 <= {{v}} < {N_ACTIONS})")


def _post_action(m: Action, known: Known) -> None:
    if (m.index >= 0) == (m.move is not None):
        both = m.index >= 0
        raise ProtocolError(
            "Action",
            "index/move",
            f"got index={m.index!r}, move={_show(m.move)}; exactly one of index in "
            f"0..{N_ACTIONS - 1} or a 3-float move is allowed, "
            f"{'not both' if both else 'not neither'}",
            reason="action",
            value=(m.index, m.move),
        )


_CHECKS: dict[type, dict[str, Check]] = {
    Join: {"session": _session, "method": _text(64, False), "wanted": _int_ge(-1)},
    Welcome: {
        "session": _session,
        "agent": _agent,
        "n_agents": _int_ge(1),
        "seed": _nonneg_int,
        "method": _text(64, False),
        "scenario": _scenario,
    },
    Observation: {
        "episode": _nonneg_int,
        "step": _nonneg_int,
        "agent": _agent,
        "pos": _vec3,
        "score": _nonneg_int,
        "energy": _nonneg_float,
        "energy_used": _nonneg_float,
        "energy_left": _nonneg_float,
        "alive": _bool,
        "executed": _bool,
        "neighbours": _agent_ids,
        "audience": _agent_ids,
        "neighbourhood_score": _nonneg_int,
        "score_free": _nonneg_int,
        "fairness_free": _unit_float,
        "n_users": _nonneg_int,
        "done": _bool,
    },
    Telemetry: {
        "sender": _agent,
        "episode": _nonneg_int,
        "step": _nonneg_int,
        "pos": _vec3,
        "score": _nonneg_int,
        "energy": _nonneg_float,
        "last_action": _floats_upto(MAX_LAST_ACTION),
        "score_free": _nonneg_int,
    },
    Action: {
        "agent": _agent,
        "episode": _nonneg_int,
        "step": _nonneg_int,
        "index": _action_index,
        "move": _opt_vec3,
    },
    Leave: {"agent": _agent, "session": _session},
    End: {"reason": _text(MAX_TEXT, True)},
}

_POST: dict[type, Callable[[Any, Known], None]] = {
    Welcome: _post_welcome,
    Observation: _post_observation,
    Action: _post_action,
}


@dataclass(frozen=True, slots=True)
class _Spec:
    cls: type
    name: str
    tag: int
    names: tuple[str, ...]
    checks: tuple[Check, ...]
    arity: int  # of the whole array, tag and version included
    head: tuple[int, int]
    get: Callable[[Any], tuple]
    double: bool  # send floats as float64
    post: Callable[[Any, Known], None] | None
    fast: Callable[[tuple, Known], Any] | None  # the valid message, or None: look closer


_FAST_GLOBALS: dict[str, Any] = {
    "_INF": float("inf"),
    "_floats_ok": _floats_ok,
    "_ids_ok": _ids_ok,
    "_session_match": SESSION_RE.fullmatch,
}


def _gen_fast(cls: type, checks: tuple[Check, ...]) -> Callable[[tuple, Known], Any] | None:
    exprs = [getattr(c, _FAST_ATTR).format(v=f"f{i}") for i, c in enumerate(checks)]
    if "False" in exprs:
        return None
    args = ", ".join(f"f{i}" for i in range(len(checks)))
    src = (
        f"def fast(arr, known):\n"
        f"    _tag, _ver, {args}, = arr\n"
        f"    if {' and '.join(exprs)}:\n"
        f"        return cls({args})\n"
        f"    return None\n"
    )
    scope = dict(_FAST_GLOBALS, cls=cls)
    exec(compile(src, f"<skycell.protocol.codec fast {cls.__name__}>", "exec"), scope)
    return scope["fast"]


def _build() -> tuple[dict[type, _Spec], dict[int, _Spec]]:
    by_cls: dict[type, _Spec] = {}
    for cls, tag in TAGS.items():
        names = tuple(f.name for f in fields(cls))
        checks = _CHECKS[cls]
        if set(checks) != set(names):  # a field added to messages.py without a checker
            raise RuntimeError(f"codec checkers for {cls.__name__} do not match its fields")
        if len(names) == 1:
            (only,) = names
            get: Callable[[Any], tuple] = lambda m, _n=only: (getattr(m, _n),)  # noqa: E731
        else:
            get = attrgetter(*names)
        by_cls[cls] = _Spec(
            cls=cls,
            name=cls.__name__,
            tag=tag,
            names=names,
            checks=tuple(checks[n] for n in names),
            arity=len(names) + 2,
            head=(tag, SCHEMA_VERSION),
            get=get,
            double=cls is Welcome,
            post=_POST.get(cls),
            fast=_gen_fast(cls, tuple(checks[n] for n in names)),
        )
    return by_cls, {s.tag: s for s in by_cls.values()}


_BY_CLS, _BY_TAG = _build()


# ---------------------------------------------------------------------------------------------
# Bounds before decoding: a payload is measured before msgpack reads it, against the largest
# legal message of the expected type(s) for the swarm's size; msgpack's own limits are a second
# fence on what it allocates while reading.


def max_size(cls: type, n_agents: int = MAX_AGENTS) -> int:
    """The most bytes a valid `cls` message can take on the wire in a swarm of `n_agents`:
    every field at its widest legal msgpack encoding (an Observation's neighbour lists hold at
    most n_agents ids). Anything longer is refused unread."""
    spec = _BY_CLS[cls]
    head = _ARRAY_HEAD + 9 + 9  # the array, tag and schema version
    return head + sum(c.size(n_agents) for c in spec.checks)  # type: ignore[attr-defined]


def _n_of(known: Known) -> int:
    if isinstance(known, range) and known.start == 0 and known.step == 1:
        return max(len(known), 1)
    return MAX_AGENTS


_Limits = tuple[int, dict[str, int]]
_LIMITS: dict[tuple[Any, int], _Limits] = {}


def _limits(expect: type | tuple[type, ...] | None, n: int) -> _Limits:
    """(largest payload, msgpack Unpacker limits) for messages of `expect` (None: any type)."""
    got = _LIMITS.get((expect, n))
    if got is not None:
        return got
    if expect is None:
        types: tuple[type, ...] = tuple(TAGS)
    else:
        types = (expect,) if type(expect) is type else tuple(expect)
    size = max(max_size(t, n) for t in types)
    if Welcome in types:  # the scenario: nested maps, lists and strings of its own
        kw = {"max_str_len": MAX_SCENARIO_BYTES, "max_array_len": 1 << 16, "max_map_len": 1 << 12}
    else:  # flat arrays of scalars and short strings, id lists, no maps
        arity = max(len(_BY_CLS[t].names) + 2 for t in types)
        kw = {
            "max_str_len": 4 * MAX_TEXT,
            "max_array_len": max(arity, n, MAX_LAST_ACTION),
            "max_map_len": 0,
        }
    # no message holds bytes or ext values; a short one still decodes, so the field checker
    # can name the field it is wrong in
    short = {"max_bin_len": 4 * MAX_TEXT, "max_ext_len": 4 * MAX_TEXT}
    got = _LIMITS[(expect, n)] = (size, {"use_list": False, "raw": False, **kw, **short})
    return got


_BY_KNOWN: dict[tuple[Any, Any], _Limits] = {}  # (expect, known_agents) -> its limits


def _limits_for(expect: type | tuple[type, ...] | None, known: Known) -> _Limits:
    got = _limits(expect, _n_of(known))
    try:
        if len(_BY_KNOWN) < 4096:
            _BY_KNOWN[(expect, known)] = got
    except TypeError:  # an unhashable container of ids: looked up again next time
        pass
    return got


# ---------------------------------------------------------------------------------------------
# Encoding


def _default(o: Any) -> Any:
    """numpy scalars and arrays (the hub is vectorised) become plain Python values."""
    tolist = getattr(o, "tolist", None)
    if tolist is not None:
        return tolist()
    raise TypeError(f"cannot encode {type(o).__name__}")


_tls = threading.local()  # msgpack Packers are not thread-safe; Zenoh callbacks run on threads


def _packers() -> tuple[msgpack.Packer, msgpack.Packer]:
    p = (
        msgpack.Packer(use_single_float=True, default=_default),
        msgpack.Packer(use_single_float=False, default=_default),
    )
    _tls.p = p
    return p


def _encode_error(spec: _Spec, msg: Any, err: Exception) -> ProtocolError:
    _packers()  # a Packer that raised mid-message is not reused
    for name in spec.names:
        v = getattr(msg, name)
        try:
            msgpack.packb(v, default=_default, use_single_float=not spec.double)
        except Exception as e:  # noqa: BLE001 - any refusal of msgpack names the field
            why = "a float beyond float32's range" if isinstance(e, OverflowError) else str(e)
            return ProtocolError(
                spec.name,
                name,
                f"got {_show(v)}; cannot encode it ({why})",
                reason="range" if isinstance(e, OverflowError) else "type",
                value=v,
            )
    return ProtocolError(spec.name, "?", f"cannot encode ({err})", reason="type")


def encode(msg: Any, *, check: bool = False) -> bytes:
    """The wire bytes of `msg`. With ``check=True`` they are decoded again before being
    returned, so a sender finds its own bad value (including a float that overflows float32)
    instead of the receiver; that costs one decode."""
    spec = _BY_CLS.get(type(msg))
    if spec is None:
        raise ProtocolError(
            type(msg).__name__,
            "type",
            f"got {type(msg).__name__}; must be one of {', '.join(c.__name__ for c in TAGS)}",
            reason="unknown_tag",
            value=msg,
        )
    p = getattr(_tls, "p", None) or _packers()
    try:
        data = p[spec.double].pack(spec.head + spec.get(msg))
    except Exception as e:  # noqa: BLE001
        raise _encode_error(spec, msg, e) from e
    if check:
        decode(data, expect=spec.cls)
    return data


def encoded_size(msg: Any) -> int:
    """Payload bytes of `msg` on the wire (before the transport's own framing)."""
    return len(encode(msg))


# ---------------------------------------------------------------------------------------------
# Decoding

_unpackb = msgpack.unpackb


def _thorough(spec: _Spec, data: bytes, arr: tuple, known: Known) -> Any:
    """Field by field: converts what may be converted (an int in a float field) and raises
    the precise error for the first field that is wrong."""
    if spec.double:  # the scenario may hold lists, which use_list=False made tuples
        arr = _unpackb(data, **{**_limits(Welcome, MAX_AGENTS)[1], "use_list": True})
    name = spec.name
    return spec.cls(
        *[
            chk(name, f, v, known)
            for chk, f, v in zip(spec.checks, spec.names, arr[2:], strict=True)
        ]
    )


def decode(
    data: bytes,
    *,
    expect: type | tuple[type, ...] | None = None,
    known_agents: Container[int] | None = None,
) -> Any:
    """The message in `data`, validated; raises `ProtocolError` on anything else.

    `expect` refuses a valid message of another type (a telemetry inbox holds only Telemetry);
    `known_agents`, when given, refuses agent ids outside it (in every id field, neighbour
    lists included). A payload longer than the largest legal message of the expected type(s)
    is refused before msgpack reads a byte of it (reason "too_big"), and msgpack reads with
    limits on string, array and map lengths from the same bound."""
    try:
        limit, unpack_kw = _BY_KNOWN[(expect, known_agents)]
    except (KeyError, TypeError):
        limit, unpack_kw = _limits_for(expect, known_agents)
    sized = type(data) is bytes or isinstance(data, bytearray | memoryview)
    if sized and len(data) > limit:
        raise ProtocolError(
            expect.__name__ if type(expect) is type else "message",
            "bytes",
            f"got {len(data)} bytes; at most {limit} allowed (the largest legal message)",
            reason="too_big",
            value=len(data),
        )
    try:
        arr = _unpackb(data, **unpack_kw)
    except Exception as e:  # noqa: BLE001 - every unpack failure is the same refusal
        raise ProtocolError(
            "message",
            "bytes",
            f"got {_show(bytes(data[:32]) if isinstance(data, bytes | bytearray) else data)}; "
            f"must be one msgpack value ({type(e).__name__}: {e})",
            reason="malformed",
        ) from None
    if type(arr) is not tuple:
        raise _fail(
            "message", "bytes", arr, "must be a msgpack array [tag, version, ...]", "not_array"
        )
    if len(arr) < 2:
        raise _fail("message", "bytes", arr, "must hold at least [tag, version]", "arity")
    tag = arr[0]
    spec = _BY_TAG.get(tag) if type(tag) is int else None
    if spec is None:
        raise _fail("message", "tag", tag, f"must be one of {sorted(_BY_TAG)}", "unknown_tag")
    version = arr[1]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise _fail(
            spec.name,
            "schema_version",
            version,
            f"supported schema version is {SCHEMA_VERSION}",
            "version",
        )
    if expect is not None:
        cls = spec.cls
        if not (cls is expect if type(expect) is type else cls in expect):
            want = expect.__name__ if type(expect) is type else "/".join(c.__name__ for c in expect)
            raise ProtocolError(
                spec.name,
                "tag",
                f"got {spec.name}; expected {want}",
                reason="unexpected",
                value=tag,
            )
    if len(arr) != spec.arity:
        raise ProtocolError(
            spec.name,
            "fields",
            f"got {len(arr) - 2} fields; must be {spec.arity - 2} ({', '.join(spec.names)})",
            reason="arity",
            value=len(arr) - 2,
        )
    msg = spec.fast(arr, known_agents) if spec.fast is not None else None
    if msg is None:
        msg = _thorough(spec, data, arr, known_agents)
    if spec.post is not None:
        spec.post(msg, known_agents)
    return msg
