"""Strict dataclass <-> dict machinery for the typed config tree.

Every config section is a dataclass. ``from_dict`` rejects unknown keys at any depth with the
dotted path and the nearest valid key, coerces ints to floats, and checks ranges declared with
``spec(default, lo=..., hi=..., unit=..., choices=...)``.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from typing import Any, TypeVar

from hotfloc_core.errors import ConfigError

T = TypeVar('T')


def spec(default: Any, *, lo: float | None = None, hi: float | None = None, unit: str = '',
         choices: tuple | None = None, doc: str = '') -> Any:
    """A dataclass field with range / choice metadata used by validation and ROS parameters."""
    meta = {'lo': lo, 'hi': hi, 'unit': unit, 'choices': choices, 'doc': doc}
    if isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: type(default)(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type[T]) -> type[T]:
    """Field default for a nested config section."""
    return dataclasses.field(default_factory=cls)


def _fail(path: str, msg: str) -> ConfigError:
    return ConfigError(f'{path}: {msg}')


def _check_scalar(path: str, value: Any, f: dataclasses.Field) -> None:
    meta = f.metadata
    unit = f" {meta.get('unit')}" if meta.get('unit') else ''
    choices = meta.get('choices')
    if choices is not None and value not in choices:
        raise _fail(path, f'{value!r} is not one of {list(choices)}')
    values = value if isinstance(value, list) else [value]
    for v in values:
        if isinstance(v, (int, float)) and not isinstance(v, bool):
            if meta.get('lo') is not None and v < meta['lo']:
                raise _fail(path, f'{v}{unit} is below the minimum {meta["lo"]}{unit}')
            if meta.get('hi') is not None and v > meta['hi']:
                raise _fail(path, f'{v}{unit} is above the maximum {meta["hi"]}{unit}')


def _coerce(path: str, value: Any, tp: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(path, value, args[0])
    if origin is list:
        if not isinstance(value, (list, tuple)):
            raise _fail(path, f'expected a list, got {type(value).__name__}')
        (item_tp,) = typing.get_args(tp)
        return [_coerce(f'{path}[{i}]', v, item_tp) for i, v in enumerate(value)]
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, path)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(path, f'expected a number, got {value!r}')
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            if isinstance(value, float) and value.is_integer():
                return int(value)
            raise _fail(path, f'expected an integer, got {value!r}')
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(path, f'expected true or false, got {value!r}')
        return value
    if tp is str:
        if not isinstance(value, str):
            raise _fail(path, f'expected a string, got {value!r}')
        return value
    return value


def from_dict(cls: type[T], data: Any, path: str = '') -> T:
    """Build dataclass ``cls`` from a (possibly partial) dict, validating every key."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise _fail(path or '<root>', f'expected a mapping, got {type(data).__name__}')
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kwargs = {}
    for key, value in data.items():
        dotted = f'{path}.{key}' if path else str(key)
        if key not in fields:
            near = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.5)
            hint = f"; did you mean '{near[0]}'?" if near else f'; valid keys: {sorted(fields)}'
            raise _fail(dotted, f'unknown key{hint}')
        value = _coerce(dotted, value, hints[key])
        if not dataclasses.is_dataclass(hints[key]):
            _check_scalar(dotted, value, fields[key])
        kwargs[key] = value
    obj = cls(**kwargs)
    validate = getattr(obj, 'validate', None)
    if callable(validate):
        validate(path)
    return obj


def to_dict(obj: Any) -> Any:
    """Dataclass tree -> plain dict (YAML-safe)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, list):
        return [to_dict(v) for v in obj]
    return obj


def flatten(obj: Any, prefix: str = '') -> dict[str, Any]:
    """Dataclass tree -> {'dotted.path': value} for scalar and list leaves."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        key = f'{prefix}{f.name}'
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, key + '.'))
        else:
            out[key] = value
    return out


def field_meta(cls: type, dotted: str) -> tuple[Any, dict]:
    """Type hint and metadata of a dotted leaf path of dataclass ``cls``."""
    head, _, rest = dotted.partition('.')
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    if head not in fields:
        raise ConfigError(f'{dotted}: unknown key')
    if rest:
        return field_meta(hints[head], rest)
    return hints[head], dict(fields[head].metadata)


def set_dotted(obj: Any, dotted: str, value: Any) -> Any:
    """Return a validated copy of dataclass tree ``obj`` with ``dotted`` set to ``value``."""
    data = to_dict(obj)
    node = data
    parts = dotted.split('.')
    for p in parts[:-1]:
        if not isinstance(node, dict) or p not in node:
            raise ConfigError(f'{dotted}: unknown key')
        node = node[p]
    if parts[-1] not in node:
        raise ConfigError(f'{dotted}: unknown key')
    node[parts[-1]] = value
    return from_dict(type(obj), data)
