"""The field checkers behind `codec.decode`: per message type, what each field may hold.

Each checker takes (message type name, field name, raw value, known agent ids), returns the
decoded value or raises one `ProtocolError` naming message, field, value and what is allowed.
Each also carries `fast`, a Python expression template true exactly when the checker would
return the value unchanged (codec.py joins them into one generated function per message type),
and `size`, the most bytes any value it accepts can take in msgpack, from which `codec.max_size`
bounds a payload before msgpack reads it. The tables `CHECKS` (per field) and `POST`
(cross-field rules) are what codec.py builds its per-type specs from.
"""

from __future__ import annotations

from collections.abc import Callable, Container
from typing import Any

from .errors import ProtocolError
from .keys import SESSION_RE
from .messages import Action, End, Join, Leave, Observation, Telemetry, Welcome

N_ACTIONS = 7  # the discrete moves 0..6 (docs/MODEL.md, Kinematics)
MAX_LAST_ACTION = 3  # the longest continuous action any method reports in telemetry
MAX_TEXT = 256  # free-text fields (method, End.reason) are short; a bigger one is garbage
MAX_AGENTS = 1000  # the most UAVs a world allows (hub/config.py UAVConfig): ids below this
MAX_SCENARIO_BYTES = 1 << 20  # a Welcome's scenario mapping: a few KB in practice

Known = Container[int] | None
Check = Callable[[str, str, Any, Known], Any]

# Each checker carries `fast`: a Python expression template over `{v}` that is true exactly when
# the checker would return `v` unchanged. `_build` joins them into one generated function per
# message type, so a valid message is accepted in a single expression and only a suspect one
# goes through the per-field checkers, which then say precisely what is wrong.
FAST_ATTR = "fast"


def _fast(check: Check, template: str, size: Callable[[int], int] | int = 9) -> Check:
    """`template` as above; `size` the most bytes any value this checker accepts can take in
    msgpack (a constant, or a function of the swarm's agent count), so `max_size` can refuse an
    oversized payload before msgpack reads it. 9 is the widest int or float (uint64, float64)."""
    check.fast = template  # type: ignore[attr-defined]
    check.size = size if callable(size) else (lambda _n, _s=size: _s)  # type: ignore[attr-defined]
    return check


ARRAY_HEAD = 5  # the widest msgpack array header (array32); a legal sender may use any width
_STR_HEAD = 5


def show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 80 else s[:77] + "..."


def fail(t: str, f: str, v: Any, allowed: str, reason: str) -> ProtocolError:
    return ProtocolError(t, f, f"got {show(v)}; {allowed}", reason=reason, value=v)


# ---------------------------------------------------------------------------------------------
# Field checkers: (message type name, field name, raw value, known agents) -> decoded value.


def _int_ge(lo: int) -> Check:
    allowed = f"must be an int >= {lo}"

    def check(t: str, f: str, v: Any, known: Known) -> int:
        if type(v) is not int:
            raise fail(t, f, v, allowed, "type")
        if v < lo:
            raise fail(t, f, v, allowed, "range")
        return v

    return _fast(check, f"(type({{v}}) is int and {{v}} >= {lo})")


_nonneg_int = _int_ge(0)


def _agent(t: str, f: str, v: Any, known: Known) -> int:
    if type(v) is not int:
        raise fail(t, f, v, "must be an agent id (int >= 0)", "type")
    if v < 0:
        raise fail(t, f, v, "must be an agent id (int >= 0)", "range")
    if known is not None and v not in known:
        raise fail(t, f, v, "not a known agent id", "unknown_agent")
    return v


_fast(_agent, "(type({v}) is int and {v} >= 0 and (known is None or {v} in known))")


def _bool(t: str, f: str, v: Any, known: Known) -> bool:
    if type(v) is not bool:
        raise fail(t, f, v, "must be a bool", "type")
    return v


_fast(_bool, "(type({v}) is bool)", 1)


def _float(t: str, f: str, v: Any, allowed: str = "must be a finite float") -> float:
    tv = type(v)
    if tv is float:
        if v - v != 0.0:  # NaN and +-inf, without a function call
            raise fail(t, f, v, allowed, "nonfinite")
        return v
    if tv is int:  # a sender may write 0 for 0.0; msgpack then sends an int
        return float(v)
    raise fail(t, f, v, allowed, "type")


def _any_float(t: str, f: str, v: Any, known: Known) -> float:
    return _float(t, f, v)


_fast(_any_float, "(type({v}) is float and {v} - {v} == 0.0)")


def _nonneg_float(t: str, f: str, v: Any, known: Known) -> float:
    x = _float(t, f, v, "must be a finite float >= 0")
    if x < 0.0:
        raise fail(t, f, v, "must be a finite float >= 0", "range")
    return x


_fast(_nonneg_float, "(type({v}) is float and 0.0 <= {v} < _INF)")


def _unit_float(t: str, f: str, v: Any, known: Known) -> float:
    x = _float(t, f, v, "must be a finite float in [0, 1]")
    if not 0.0 <= x <= 1.0:
        raise fail(t, f, v, "must be a finite float in [0, 1]", "range")
    return x


_fast(_unit_float, "(type({v}) is float and 0.0 <= {v} <= 1.0)")


def _vec3(t: str, f: str, v: Any, known: Known) -> tuple[float, float, float]:
    if type(v) is not tuple or len(v) != 3:
        raise fail(t, f, v, "must be an array of 3 finite floats", "type")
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
_fast(_vec3, _VEC3_FAST, ARRAY_HEAD + 3 * 9)


def _opt_vec3(t: str, f: str, v: Any, known: Known) -> tuple[float, float, float] | None:
    return None if v is None else _vec3(t, f, v, known)


_fast(_opt_vec3, "({v} is None or " + _VEC3_FAST + ")", ARRAY_HEAD + 3 * 9)


def floats_ok(v: tuple) -> bool:
    for x in v:
        if type(x) is not float or x - x != 0.0:
            return False
    return True


def _floats_upto(n: int) -> Check:
    allowed = f"must be an array of at most {n} finite floats"

    def check(t: str, f: str, v: Any, known: Known) -> tuple[float, ...]:
        if type(v) is not tuple or len(v) > n:
            raise fail(t, f, v, allowed, "type")
        return tuple(_float(t, f"{f}[{i}]", x) for i, x in enumerate(v))

    return _fast(
        check,
        f"(type({{v}}) is tuple and (not {{v}} or (len({{v}}) <= {n} and floats_ok({{v}}))))",
        ARRAY_HEAD + 9 * n,
    )


def _agent_ids(t: str, f: str, v: Any, known: Known) -> tuple[int, ...]:
    if type(v) is not tuple:
        raise fail(t, f, v, "must be an array of agent ids", "type")
    for i, x in enumerate(v):
        _agent(t, f"{f}[{i}]", x, known)
    if len(set(v)) != len(v):
        raise fail(t, f, v, "agent ids must be distinct", "range")
    return v


def ids_ok(v: tuple, known: Known) -> bool:
    for x in v:
        if type(x) is not int or x < 0 or (known is not None and x not in known):
            return False
    return len(set(v)) == len(v)


_fast(_agent_ids, "(type({v}) is tuple and ids_ok({v}, known))", lambda n: ARRAY_HEAD + 9 * n)


def _text(max_len: int, empty: bool) -> Check:
    allowed = f"must be a string of {0 if empty else 1}..{max_len} characters"

    def check(t: str, f: str, v: Any, known: Known) -> str:
        if type(v) is not str:
            raise fail(t, f, v, allowed, "type")
        if len(v) > max_len or (not empty and not v):
            raise fail(t, f, v, allowed, "range")
        return v

    return _fast(
        check,
        f"(type({{v}}) is str and {0 if empty else 1} <= len({{v}}) <= {max_len})",
        _STR_HEAD + 4 * max_len,  # UTF-8: at most 4 bytes a character
    )


def _session(t: str, f: str, v: Any, known: Known) -> str:
    allowed = f"must be a session id matching {SESSION_RE.pattern}"
    if type(v) is not str:
        raise fail(t, f, v, allowed, "type")
    if SESSION_RE.fullmatch(v) is None:
        raise fail(t, f, v, allowed, "range")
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
        raise fail(t, f, v, "must be a map of str keys to plain values", "type")
    return v


_fast(_scenario, "False", MAX_SCENARIO_BYTES)  # rare (one per join): the thorough path


# ---------------------------------------------------------------------------------------------
# Cross-field checks, after every field passed on its own.


def _post_welcome(m: Welcome, known: Known) -> None:
    if m.agent >= m.n_agents:
        raise fail("Welcome", "agent", m.agent, f"must be < n_agents = {m.n_agents}", "range")


def _post_observation(m: Observation, known: Known) -> None:
    if m.score > m.n_users:
        raise fail("Observation", "score", m.score, f"must be <= n_users = {m.n_users}", "range")
    if m.score_free > m.n_users:
        raise fail(
            "Observation", "score_free", m.score_free, f"must be <= n_users = {m.n_users}", "range"
        )
    for name in ("neighbours", "audience"):
        ids = getattr(m, name)
        if m.agent in ids:
            raise fail("Observation", name, ids, f"must not hold the agent {m.agent}", "range")


def _action_index(t: str, f: str, v: Any, known: Known) -> int:
    allowed = f"must be an int in 0..{N_ACTIONS - 1}, or -1 when a move is given"
    if type(v) is not int:
        raise fail(t, f, v, allowed, "type")
    if not -1 <= v < N_ACTIONS:
        raise fail(t, f, v, allowed, "range")
    return v


_fast(_action_index, f"(type({{v}}) is int and -1 <= {{v}} < {N_ACTIONS})")


def _post_action(m: Action, known: Known) -> None:
    if (m.index >= 0) == (m.move is not None):
        both = m.index >= 0
        raise ProtocolError(
            "Action",
            "index/move",
            f"got index={m.index!r}, move={show(m.move)}; exactly one of index in "
            f"0..{N_ACTIONS - 1} or a 3-float move is allowed, "
            f"{'not both' if both else 'not neither'}",
            reason="action",
            value=(m.index, m.move),
        )


CHECKS: dict[type, dict[str, Check]] = {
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

POST: dict[type, Callable[[Any, Known], None]] = {
    Welcome: _post_welcome,
    Observation: _post_observation,
    Action: _post_action,
}
