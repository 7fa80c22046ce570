"""Conversion between typed records and plain data (msgpack bodies, JSON), with validation.

One converter serves both the extension PDUs' msgpack schema and the ``dve pdu`` JSON
form, so what a user writes in JSON is checked by exactly the rules the wire uses.

Converters are built once per (type, JSON or not) and cached: resolving type hints and
dispatching on them for every value cost about a millisecond per TrackerState PDU, too
much for a 120 Hz device stream. A converter is a closure ``(value, path) -> typed``;
``path`` names the field for error messages only.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from collections.abc import Callable
from typing import Any, Union

Converter = Callable[[Any, str], Any]


class PlainDataError(ValueError):
    """Plain data that does not fit the expected type; ``path`` names the bad field."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path or 'value'}: {message}")
        self.path = path


#: How many characters of an untrusted name (a map key) an error message shows.
_NAME_CHARS = 40
#: How many unknown field names an error message lists.
_NAMES_SHOWN = 5


def describe(value: Any) -> str:
    """A short description of an untrusted value for an error message: a number as it is,
    anything else by type and size. Never a repr, which recurses into nested values and
    is as long as they are."""
    if value is None or isinstance(value, bool | float):
        return str(value)
    if isinstance(value, int):
        return str(value) if -(2**64) <= value < 2**64 else "a very large integer"
    if isinstance(value, str | bytes | list | tuple | dict):
        return f"a {type(value).__name__} of length {len(value)}"
    return f"a {type(value).__name__}"


def _name(key: Any) -> str:
    """A map key as an error message shows it: a string cut short, any other type named."""
    if not isinstance(key, str):
        return f"<{type(key).__name__}>"
    return key if len(key) <= _NAME_CHARS else key[:_NAME_CHARS] + "..."


def _unknown(names: set[Any]) -> str:
    shown = sorted(_name(name) for name in names)
    more = f" and {len(shown) - _NAMES_SHOWN} more" if len(shown) > _NAMES_SHOWN else ""
    return f"unknown field(s) {', '.join(shown[:_NAMES_SHOWN])}{more}"


def _is_namedtuple(hint: Any) -> bool:
    return isinstance(hint, type) and issubclass(hint, tuple) and hasattr(hint, "_fields")


def to_plain(value: Any, *, json: bool = False) -> Any:
    """Typed value to plain data.

    NamedTuples become lists (compact on the wire) or, for JSON, maps with their field
    names; bytes stay bytes, or become hex strings for JSON.
    """
    kind = type(value)
    if kind in _LEAVES:
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: to_plain(getattr(value, f.name), json=json) for f in dataclasses.fields(value)
        }
    if _is_namedtuple(type(value)):
        if json:
            return {k: to_plain(v, json=json) for k, v in zip(value._fields, value, strict=True)}
        return [to_plain(v, json=json) for v in value]
    if isinstance(value, list | tuple):
        return [to_plain(v, json=json) for v in value]
    if isinstance(value, dict):
        return {k: to_plain(v, json=json) for k, v in value.items()}
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex() if json else bytes(value)
    if isinstance(value, int) and not isinstance(value, bool):
        return int(value)  # IntEnum members travel as plain numbers
    return value


#: Types that are plain data already (checked first: they are most of the leaves).
_LEAVES = frozenset({float, str, bool, type(None), int})


def from_plain(value: Any, hint: Any, *, json: bool = False, path: str = "") -> Any:
    """Plain data to the typed value ``hint`` describes, or :class:`PlainDataError`."""
    return converter(hint, json)(value, path)


def check_fields(
    value: Any, cls: Any, *, json: bool, path: str, skip: tuple[str, ...] = ()
) -> dict[str, Any]:
    """The validated keyword arguments of dataclass ``cls`` from a map of its fields.

    Unknown and missing fields are errors; ``field(metadata={"max_len": N})`` caps lists.
    """
    return _fields_converter(cls, json, skip)(value, path)


@functools.cache
def converter(hint: Any, json: bool) -> Converter:
    """The cached converter for one type hint."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return lambda value, path: value
    if origin is Union or origin is types.UnionType:
        return _union(tuple(converter(option, json) for option in typing.get_args(hint)))
    if hint in _SCALARS:
        return _SCALARS[hint]
    if hint is bytes:
        return _hex_bytes if json else _raw_bytes
    if _is_namedtuple(hint):
        return _namedtuple(hint, json)
    if dataclasses.is_dataclass(hint):
        fields = _fields_converter(hint, json, ())
        return lambda value, path: hint(**fields(value, path))
    if origin in (tuple, list):
        return _sequence(hint, origin, json)
    if origin is dict:
        key_hint, value_hint = typing.get_args(hint)
        return _mapping(converter(key_hint, json), converter(value_hint, json))
    raise TypeError(f"no plain-data rule for type {hint!r}")


def _fail(path: str, expected: str, value: Any) -> PlainDataError:
    return PlainDataError(path, f"expected {expected}, got {type(value).__name__}")


def _none(value: Any, path: str) -> None:
    if value is not None:
        raise _fail(path, "nothing (null)", value)


def _bool(value: Any, path: str) -> bool:
    if not isinstance(value, bool):
        raise _fail(path, "a boolean", value)
    return value


def _int(value: Any, path: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise _fail(path, "an integer", value)
    return value


def _float(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(path, "a number", value)
    if not math.isfinite(value):
        raise PlainDataError(path, "NaN or infinity is not allowed")
    return float(value)


def _str(value: Any, path: str) -> str:
    if not isinstance(value, str):
        raise _fail(path, "a string", value)
    return value


_SCALARS: dict[Any, Converter] = {
    type(None): _none,
    bool: _bool,
    int: _int,
    float: _float,
    str: _str,
}


def _raw_bytes(value: Any, path: str) -> bytes:
    if isinstance(value, bytes):
        return value
    raise _fail(path, "bytes", value)


def _hex_bytes(value: Any, path: str) -> bytes:
    if isinstance(value, str):
        try:
            return bytes.fromhex(value)
        except ValueError as exc:
            raise PlainDataError(path, "expected hex digits") from exc
    return _raw_bytes(value, path)


def _union(options: tuple[Converter, ...]) -> Converter:
    def convert(value: Any, path: str) -> Any:
        errors: list[str] = []
        for option in options:
            try:
                return option(value, path)
            except PlainDataError as exc:
                errors.append(str(exc))
        raise PlainDataError(path, "fits none of: " + "; ".join(errors))

    return convert


def _namedtuple(hint: Any, json: bool) -> Converter:
    hints = typing.get_type_hints(hint)
    names = hint._fields
    items = tuple((name, converter(hints[name], json)) for name in names)
    make = hint._make

    def convert(value: Any, path: str) -> Any:
        if isinstance(value, dict):
            unknown = set(value) - set(names)
            if unknown:
                raise PlainDataError(path, _unknown(unknown))
            by_name = dict(items)
            typed = {k: by_name[k](v, f"{path}.{k}") for k, v in value.items()}
            try:
                return hint(**typed)
            except TypeError as exc:
                raise PlainDataError(path, str(exc)) from exc
        if not isinstance(value, list | tuple):
            raise PlainDataError(path, f"expected a {hint.__name__} (list or map)")
        if len(value) != len(names):
            raise PlainDataError(
                path, f"expected {len(names)} values for {hint.__name__}, got {len(value)}"
            )
        return make(conv(v, f"{path}.{name}") for (name, conv), v in zip(items, value, strict=True))

    return convert


def _sequence(hint: Any, origin: Any, json: bool) -> Converter:
    args = typing.get_args(hint)
    if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
        parts = tuple(converter(arg, json) for arg in args)

        def fixed(value: Any, path: str) -> tuple[Any, ...]:
            if not isinstance(value, list | tuple):
                raise _fail(path, "a list", value)
            if len(value) != len(parts):
                raise PlainDataError(path, f"expected {len(parts)} values, got {len(value)}")
            return tuple(
                conv(v, f"{path}[{i}]")
                for i, (conv, v) in enumerate(zip(parts, value, strict=True))
            )

        return fixed
    item = converter(args[0], json) if args else converter(Any, json)
    make = tuple if origin is tuple else list

    def varying(value: Any, path: str) -> Any:
        if not isinstance(value, list | tuple):
            raise _fail(path, "a list", value)
        return make(item(v, f"{path}[{i}]") for i, v in enumerate(value))

    return varying


def _mapping(key: Converter, item: Converter) -> Converter:
    def convert(value: Any, path: str) -> dict[Any, Any]:
        if not isinstance(value, dict):
            raise _fail(path, "a map", value)
        return {key(k, f"{path}.<key>"): item(v, f"{path}.{_name(k)}") for k, v in value.items()}

    return convert


@functools.cache
def _fields_converter(cls: Any, json: bool, skip: tuple[str, ...]) -> Converter:
    hints = typing.get_type_hints(cls)
    table = tuple(
        (
            f.name,
            converter(hints[f.name], json),
            f.default is not dataclasses.MISSING or f.default_factory is not dataclasses.MISSING,
            f.metadata.get("max_len"),
        )
        for f in dataclasses.fields(cls)
        if f.name not in skip
    )
    known = frozenset(name for name, *_ in table)

    def convert(value: Any, path: str) -> dict[str, Any]:
        if not isinstance(value, dict):
            raise _fail(path, "a map", value)
        if not known.issuperset(value):
            raise PlainDataError(path, _unknown(set(value) - known))
        kwargs: dict[str, Any] = {}
        for name, conv, optional, max_len in table:
            if name not in value:
                if not optional:
                    raise PlainDataError(f"{path}.{name}" if path else name, "missing")
                continue
            where = f"{path}.{name}" if path else name
            item = conv(value[name], where)
            if max_len is not None and len(item) > max_len:
                raise PlainDataError(where, f"{len(item)} items, at most {max_len} allowed")
            kwargs[name] = item
        return kwargs

    return convert
