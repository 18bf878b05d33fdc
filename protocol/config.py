"""Strict loading of nested configuration dataclasses from plain mappings (TOML, JSON, CLI).

Hub and agent configurations are dataclasses of their own modules; this module only knows how
to fill any such dataclass from a mapping and refuse what does not fit. It lives in
`protocol/` because both sides load configuration and it knows nothing of physics or learning.

Every refusal is a :class:`ConfigError` that names the dotted field, the value given and what
is allowed, so a typo in a scenario file never becomes a silently ignored key.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from collections.abc import Mapping
from typing import Any, Literal, get_args, get_origin


class ConfigError(ValueError):
    """A configuration value that does not fit; the message names field, value and allowed."""

    def __init__(self, field: str, value: Any, allowed: str, source: str | None = None):
        self.field = field
        self.value = value
        self.allowed = allowed
        self.source = source
        where = f"{source}: " if source else ""
        super().__init__(f"{where}{field} = {value!r}: {allowed}")


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin in (list, tuple):
        args = get_args(tp)
        inner = _type_name(args[0]) if args else "values"
        return f"a list of {inner}"
    if tp is type(None):
        return "nothing (null)"
    if dataclasses.is_dataclass(tp):
        return f"a table of {tp.__name__} fields"
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, field: str, source: str | None) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed:
            raise ConfigError(field, value, _type_name(tp), source)
        return value
    if origin in (typing.Union, types.UnionType):
        errors = []
        for arg in get_args(tp):
            if arg is type(None):
                if value is None:
                    return None
                continue
            try:
                return _convert(arg, value, field, source)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(field, value, "must be " + _type_name(tp), source)
    if origin in (list, tuple):
        if not isinstance(value, list | tuple):
            raise ConfigError(field, value, "must be " + _type_name(tp), source)
        args = get_args(tp)
        inner = args[0] if args else Any
        items = [_convert(inner, v, f"{field}[{i}]", source) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(tp):
        if dataclasses.is_dataclass(value) and isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(field, value, "must be " + _type_name(tp), source)
        return from_mapping(tp, value, prefix=field, source=source)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(field, value, "must be true or false", source)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise ConfigError(field, value, "must be a whole number", source)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(field, value, "must be a number", source)
        if not math.isfinite(float(value)):
            raise ConfigError(field, value, "must be a finite number", source)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(field, value, "must be a string", source)
        return value
    return value


def from_mapping(cls: type, data: Mapping[str, Any], prefix: str = "", source: str | None = None):
    """Build dataclass `cls` from `data`; unknown keys and ill-typed values are errors.

    Fields absent from `data` keep their dataclass defaults. After construction the
    dataclass's own `validate()` (if any) runs, so range checks live next to the fields.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}.{key}" if prefix else key
        if key not in fields:
            allowed = ", ".join(sorted(fields))
            raise ConfigError(dotted, value, f"unknown key; allowed keys here: {allowed}", source)
        kwargs[key] = _convert(hints[key], value, dotted, source)
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ConfigError as exc:
            if prefix and not exc.field.startswith(prefix):
                raise ConfigError(f"{prefix}.{exc.field}", exc.value, exc.allowed, source) from None
            if source and not exc.source:
                raise ConfigError(exc.field, exc.value, exc.allowed, source) from None
            raise
    return obj


def to_mapping(obj: Any) -> Any:
    """The inverse of :func:`from_mapping`: plain dicts/lists, ready for TOML, JSON or msgpack."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, list | tuple):
        return [to_mapping(v) for v in obj]
    return obj


# How deep arrays and tables may nest in a scenario or experiment file or a --set value: the
# deepest a scenario has is 4 (world.users[i].field); Python's TOML reader recurses once per
# level and a 100,000-deep array ended in a RecursionError 3,000 lines long.
MAX_TOML_DEPTH = 32


def _depth(value: Any) -> int:
    """How deep lists and tables nest in `value` (a scalar: 0), without recursing."""
    deepest, todo = 0, [(value, 0)]
    while todo:
        v, d = todo.pop()
        if isinstance(v, dict):
            v = list(v.values())
        elif not isinstance(v, list):
            continue
        deepest = max(deepest, d + 1)
        todo.extend((x, d + 1) for x in v)
    return deepest


def loads_toml(text: str, field: str, source: str | None = None) -> dict[str, Any]:
    """`tomllib.loads(text)`, refusing arrays or tables nested more than `MAX_TOML_DEPTH`
    deep with one line (ConfigError naming `field` and `source`); a syntax error is left to
    the caller (tomllib.TOMLDecodeError)."""
    import tomllib

    too_deep = (
        f"arrays or tables nest more than {MAX_TOML_DEPTH} deep (allowed: 0..{MAX_TOML_DEPTH})"
    )
    try:
        data = tomllib.loads(text)
    except RecursionError:
        raise ConfigError(field, source, too_deep) from None
    if _depth(data) - 1 > MAX_TOML_DEPTH:  # the document's own table is not a level
        raise ConfigError(field, source, too_deep)
    return data


def parse_override(text: str) -> tuple[list[str], Any]:
    """`uavs.count=12` -> (['uavs', 'count'], 12). The value is read as a TOML value when it
    parses as one (numbers, booleans, strings in quotes, lists), else taken as a bare string."""
    import tomllib

    if "=" not in text:
        raise ConfigError("--set", text, "must look like section.field=value")
    key, raw = text.split("=", 1)
    path = [p for p in key.strip().split(".") if p]
    if not path:
        raise ConfigError("--set", text, "must look like section.field=value")
    try:
        value = loads_toml(f"v = {raw.strip()}", "--set", key.strip())["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return path, value


def apply_override(data: dict[str, Any], path: list[str], value: Any) -> None:
    """Set `value` at `path` inside nested dict `data` (creating tables). List items are
    addressed by index: `users.groups.1.mobility=rw`."""
    node: Any = data
    for i, part in enumerate(path[:-1]):
        if isinstance(node, list):
            node = node[_index(part, path[: i + 1], node)]
            continue
        node = node.setdefault(part, {})
    last = path[-1]
    if isinstance(node, list):
        node[_index(last, path, node)] = value
    else:
        node[last] = value


def _index(part: str, path: list[str], node: list) -> int:
    if not part.isdigit() or int(part) >= len(node):
        raise ConfigError(".".join(path), part, f"must be a list index 0..{len(node) - 1}")
    return int(part)


def check(condition: bool, field: str, value: Any, allowed: str) -> None:
    """Raise ConfigError(field, value, allowed) unless `condition` holds; for validate()."""
    if not condition:
        raise ConfigError(field, value, allowed)
