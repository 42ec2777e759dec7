"""A small strict loader from plain YAML data into frozen dataclasses.

Every key of a configuration is a dataclass field. A field's ``metadata`` may carry ``doc``
(one line for ``qbot config-keys`` and the README) and ``check`` (a predicate with a reason,
``(callable, "must be > 0")``). Loading reports the *first* problem as one
:class:`~qbot_runtime.errors.ConfigError` that names the file, the dotted key and the reason:
a wrong type, a missing key or an unknown key.

Supported field types: ``bool``, ``int``, ``float``, ``str``, ``Literal[...]``, ``X | None``,
``tuple[float, ...]`` of fixed length, ``list[X]`` and nested dataclasses.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from typing import Any, Callable, Iterator, Literal, get_args, get_origin, get_type_hints

from qbot_runtime.errors import ConfigError

_MISSING = dataclasses.MISSING
_DECIMAL = re.compile(r"[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?")


def key(default: Any = _MISSING, doc: str = "", check: tuple[Callable[[Any], bool], str] | None = None):
    """Declare a configuration key: its default (absent = required), a doc line, a check."""
    meta = {"doc": doc, "check": check}
    if default is _MISSING:
        return dataclasses.field(metadata=meta)
    if isinstance(default, (list, dict)) or dataclasses.is_dataclass(default):
        value = default
        return dataclasses.field(default_factory=lambda: _copy(value), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def _copy(value: Any) -> Any:
    if isinstance(value, list):
        return [_copy(v) for v in value]
    if isinstance(value, dict):
        return {k: _copy(v) for k, v in value.items()}
    return value  # frozen dataclasses and scalars are immutable


def positive(v: Any) -> bool:
    return v > 0


def non_negative(v: Any) -> bool:
    return v >= 0


def probability(v: Any) -> bool:
    return 0.0 <= v <= 1.0


def _type_name(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in get_args(tp))
    if origin is tuple:
        return f"a list of {len(get_args(tp))} numbers"
    if origin is list:
        return f"a list of {_type_name(get_args(tp)[0])}"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if tp is type(None):
        return "null"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _fail(reason: str, path: str, source: str | None) -> typing.NoReturn:
    raise ConfigError(reason, source=source, key=path or None)


def coerce(value: Any, tp: Any, path: str, source: str | None) -> Any:
    """Check ``value`` against the type ``tp`` and return it in the dataclass form."""
    origin = get_origin(tp)
    if origin is Literal:
        if value in get_args(tp) and type(value) in {type(a) for a in get_args(tp)}:
            return value
        _fail(f"must be {_type_name(tp)}, got {value!r}", path, source)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        sections = [a for a in args if dataclasses.is_dataclass(a)]
        if isinstance(value, dict) and len(sections) == 1:  # a section written out: its own error names the key
            return coerce(value, sections[0], path, source)
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce(value, arg, path, source)
            except ConfigError:
                pass
        _fail(f"must be {_type_name(tp)}, got {value!r}", path, source)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            _fail(f"must be {_type_name(tp)}, got {value!r}", path, source)
        return tuple(coerce(v, a, f"{path}.{i}", source) for i, (v, a) in enumerate(zip(value, args)))
    if origin is list:
        (arg,) = get_args(tp)
        if not isinstance(value, list):
            _fail(f"must be {_type_name(tp)}, got {value!r}", path, source)
        return [coerce(v, arg, f"{path}.{i}", source) for i, v in enumerate(value)]
    if dataclasses.is_dataclass(tp):
        return build(tp, value, path, source)
    if tp is float:
        if isinstance(value, str) and _DECIMAL.fullmatch(value.strip()):
            value = float(value)  # YAML 1.1 reads 1e-3 (no dot) as a string; YAML 1.2 and people mean a number
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(f"must be a number, got {value!r}", path, source)
        if value != value or value in (float("inf"), float("-inf")):
            _fail(f"must be finite, got {value!r}", path, source)
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(f"must be an integer, got {value!r}", path, source)
        return value
    if tp is bool:
        if not isinstance(value, bool):
            _fail(f"must be true or false, got {value!r}", path, source)
        return value
    if tp is str:
        if not isinstance(value, str):
            _fail(f"must be a string, got {value!r}", path, source)
        return value
    raise TypeError(f"unsupported config type {tp!r} at {path}")  # a bug in the schema


def build(cls: type, data: Any, path: str = "", source: str | None = None) -> Any:
    """Build the dataclass ``cls`` from a mapping, strictly."""
    if not isinstance(data, dict):
        _fail(f"must be a mapping, got {data!r}", path, source)
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for name in data:
        if name not in fields:
            known = ", ".join(sorted(fields))
            _fail(f"unknown key (known keys: {known})", _join(path, str(name)), source)
    kwargs = {}
    for name, f in fields.items():
        sub = _join(path, name)
        if name not in data:
            if f.default is _MISSING and f.default_factory is _MISSING:
                _fail("missing required key", sub, source)
            continue
        value = coerce(data[name], hints[name], sub, source)
        check = f.metadata.get("check")
        if check is not None and value is not None and not check[0](value):
            _fail(f"{check[1]}, got {value!r}", sub, source)
        kwargs[name] = value
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        problem = validate()
        if problem:
            k, reason = problem
            _fail(reason, _join(path, k), source)
    return obj


def _join(path: str, name: str) -> str:
    return f"{path}.{name}" if path else name


def to_data(obj: Any) -> Any:
    """The plain (YAML-able) form of a config dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_data(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_data(v) for v in obj]
    return obj


def describe(cls: type, prefix: str = "") -> Iterator[tuple[str, str, str, str]]:
    """Yield ``(dotted key, type, default, doc)`` for every key of ``cls``, depth first."""
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        name = _join(prefix, f.name)
        if dataclasses.is_dataclass(tp):
            yield name, "section", "", f.metadata.get("doc", "")
            yield from describe(tp, name)
            continue
        if f.default is not _MISSING:
            default = repr(to_data(f.default))
        elif f.default_factory is not _MISSING:
            default = repr(to_data(f.default_factory()))
        else:
            default = "(required)"
        yield name, _type_name(tp), default, f.metadata.get("doc", "")


def apply_override(data: dict, assignment: str, cls: type, source: str | None) -> None:
    """Apply one ``dotted.key=value`` (value read as YAML) to raw config data, in place.

    The key must name a field of the schema (list items by index, ``robots.0.position``).
    """
    import yaml

    if "=" not in assignment:
        raise ConfigError(f"--set expects dotted.key=value, got {assignment!r}", source="--set")
    dotted, raw = assignment.split("=", 1)
    dotted = dotted.strip()
    try:
        value = yaml.safe_load(raw)
    except yaml.YAMLError as exc:
        raise ConfigError(f"value is not valid YAML ({exc.__class__.__name__})", source="--set", key=dotted) from None
    parts = dotted.split(".")
    node: Any = data
    tp: Any = cls
    for i, part in enumerate(parts):
        last = i == len(parts) - 1
        if dataclasses.is_dataclass(tp):
            names = {f.name for f in dataclasses.fields(tp)}
            if part not in names:
                raise ConfigError(f"unknown key {part!r} (known: {', '.join(sorted(names))})", source="--set", key=dotted)
            tp = get_type_hints(tp)[part]
            if last:
                node[part] = value
                return
            if part not in node:
                node[part] = {} if dataclasses.is_dataclass(_strip_optional(tp)) else None
            node = node[part]
            tp = _strip_optional(tp)
        elif get_origin(tp) in (list, tuple):
            if not part.isdigit() or not isinstance(node, list) or int(part) >= len(node):
                raise ConfigError(f"no list item {part!r}", source="--set", key=dotted)
            idx = int(part)
            args = get_args(tp)
            tp = args[0] if get_origin(tp) is list else args[min(idx, len(args) - 1)]
            if last:
                node[idx] = value
                return
            node = node[idx]
        else:
            raise ConfigError(f"{'.'.join(parts[:i])} has no sub-keys", source="--set", key=dotted)


def _strip_optional(tp: Any) -> Any:
    if get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return tp
