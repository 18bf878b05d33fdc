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

from .errors import ProtocolError
from .fields import (
    ARRAY_HEAD,
    CHECKS,
    FAST_ATTR,
    MAX_AGENTS,
    MAX_LAST_ACTION,
    MAX_SCENARIO_BYTES,
    MAX_TEXT,
    N_ACTIONS,
    POST,
    Check,
    Known,
    fail,
    floats_ok,
    ids_ok,
    show,
)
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
    "floats_ok": floats_ok,
    "ids_ok": ids_ok,
    "_session_match": SESSION_RE.fullmatch,
}


def _gen_fast(cls: type, checks: tuple[Check, ...]) -> Callable[[tuple, Known], Any] | None:
    exprs = [getattr(c, FAST_ATTR).format(v=f"f{i}") for i, c in enumerate(checks)]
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
        checks = CHECKS[cls]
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
            post=POST.get(cls),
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
    head = ARRAY_HEAD + 9 + 9  # the array, tag and schema version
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
                f"got {show(v)}; cannot encode it ({why})",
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
            f"got {show(bytes(data[:32]) if isinstance(data, bytes | bytearray) else data)}; "
            f"must be one msgpack value ({type(e).__name__}: {e})",
            reason="malformed",
        ) from None
    if type(arr) is not tuple:
        raise fail(
            "message", "bytes", arr, "must be a msgpack array [tag, version, ...]", "not_array"
        )
    if len(arr) < 2:
        raise fail("message", "bytes", arr, "must hold at least [tag, version]", "arity")
    tag = arr[0]
    spec = _BY_TAG.get(tag) if type(tag) is int else None
    if spec is None:
        raise fail("message", "tag", tag, f"must be one of {sorted(_BY_TAG)}", "unknown_tag")
    version = arr[1]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise fail(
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
