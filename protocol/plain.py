"""Conversion between typed records and plain data (msgpack bodies, JSON), with validation.

One converter serves both the extension PDUs' msgpack schema and the ``dve pdu`` JSON
form, so what a user writes in JSON is checked by exactly the rules the wire uses.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from typing import Any, Union


class PlainDataError(ValueError):
    """Plain data that does not fit the expected type; ``path`` names the bad field."""

    def __init__(self, path: str, message: str) -> None:
        super().__init__(f"{path or 'value'}: {message}")
        self.path = path


def _is_namedtuple(hint: Any) -> bool:
    return isinstance(hint, type) and issubclass(hint, tuple) and hasattr(hint, "_fields")


def to_plain(value: Any, *, json: bool = False) -> Any:
    """Typed value to plain data.

    NamedTuples become lists (compact on the wire) or, for JSON, maps with their field
    names; bytes stay bytes, or become hex strings for JSON.
    """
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


def from_plain(value: Any, hint: Any, *, json: bool = False, path: str = "") -> Any:
    """Plain data to the typed value ``hint`` describes, or :class:`PlainDataError`."""
    origin = typing.get_origin(hint)
    if hint is Any:
        return value
    if origin is Union or origin is types.UnionType:
        return _from_union(value, typing.get_args(hint), json, path)
    if hint is type(None):
        if value is not None:
            raise PlainDataError(path, f"expected nothing (null), got {type(value).__name__}")
        return None
    if hint is bool:
        if not isinstance(value, bool):
            raise PlainDataError(path, f"expected a boolean, got {type(value).__name__}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise PlainDataError(path, f"expected an integer, got {type(value).__name__}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise PlainDataError(path, f"expected a number, got {type(value).__name__}")
        if not math.isfinite(value):
            raise PlainDataError(path, "NaN or infinity is not allowed")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise PlainDataError(path, f"expected a string, got {type(value).__name__}")
        return value
    if hint is bytes:
        return _from_bytes(value, json, path)
    if _is_namedtuple(hint):
        return _from_namedtuple(value, hint, json, path)
    if dataclasses.is_dataclass(hint):
        return hint(**check_fields(value, hint, json=json, path=path))
    if origin in (tuple, list):
        return _from_sequence(value, hint, origin, json, path)
    if origin is dict:
        key_hint, value_hint = typing.get_args(hint)
        if not isinstance(value, dict):
            raise PlainDataError(path, f"expected a map, got {type(value).__name__}")
        return {
            from_plain(k, key_hint, json=json, path=f"{path}.<key>"): from_plain(
                v, value_hint, json=json, path=f"{path}.{k}"
            )
            for k, v in value.items()
        }
    raise TypeError(f"no plain-data rule for type {hint!r}")


def check_fields(
    value: Any, cls: Any, *, json: bool, path: str, skip: tuple[str, ...] = ()
) -> dict[str, Any]:
    """The validated keyword arguments of dataclass ``cls`` from a map of its fields.

    Unknown and missing fields are errors; ``field(metadata={"max_len": N})`` caps lists.
    """
    if not isinstance(value, dict):
        raise PlainDataError(path, f"expected a map, got {type(value).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name not in skip}
    unknown = set(value) - set(fields)
    if unknown:
        raise PlainDataError(path, f"unknown field(s) {', '.join(sorted(map(str, unknown)))}")
    kwargs: dict[str, Any] = {}
    for name, field in fields.items():
        where = f"{path}.{name}" if path else name
        if name not in value:
            has_default = field.default is not dataclasses.MISSING
            if not has_default and field.default_factory is dataclasses.MISSING:
                raise PlainDataError(where, "missing")
            continue
        item = from_plain(value[name], hints[name], json=json, path=where)
        max_len = field.metadata.get("max_len")
        if max_len is not None and len(item) > max_len:
            raise PlainDataError(where, f"{len(item)} items, at most {max_len} allowed")
        kwargs[name] = item
    return kwargs


def _from_union(value: Any, options: tuple[Any, ...], json: bool, path: str) -> Any:
    errors: list[str] = []
    for option in options:
        try:
            return from_plain(value, option, json=json, path=path)
        except PlainDataError as exc:
            errors.append(str(exc))
    raise PlainDataError(path, "fits none of: " + "; ".join(errors))


def _from_bytes(value: Any, json: bool, path: str) -> bytes:
    if json and isinstance(value, str):
        try:
            return bytes.fromhex(value)
        except ValueError as exc:
            raise PlainDataError(path, "expected hex digits") from exc
    if isinstance(value, bytes):
        return value
    raise PlainDataError(path, f"expected bytes, got {type(value).__name__}")


def _from_namedtuple(value: Any, hint: Any, json: bool, path: str) -> Any:
    hints = typing.get_type_hints(hint)
    names = hint._fields
    if isinstance(value, dict):
        unknown = set(value) - set(names)
        if unknown:
            raise PlainDataError(path, f"unknown field(s) {', '.join(sorted(map(str, unknown)))}")
        items = {
            k: from_plain(v, hints[k], json=json, path=f"{path}.{k}") for k, v in value.items()
        }
        try:
            return hint(**items)
        except TypeError as exc:
            raise PlainDataError(path, str(exc)) from exc
    if not isinstance(value, list | tuple):
        raise PlainDataError(path, f"expected a {hint.__name__} (list or map)")
    if len(value) != len(names):
        raise PlainDataError(
            path, f"expected {len(names)} values for {hint.__name__}, got {len(value)}"
        )
    return hint._make(
        from_plain(v, hints[k], json=json, path=f"{path}.{k}")
        for k, v in zip(names, value, strict=True)
    )


def _from_sequence(value: Any, hint: Any, origin: Any, json: bool, path: str) -> Any:
    if not isinstance(value, list | tuple):
        raise PlainDataError(path, f"expected a list, got {type(value).__name__}")
    args = typing.get_args(hint)
    if origin is tuple and not (len(args) == 2 and args[1] is Ellipsis):
        if len(value) != len(args):
            raise PlainDataError(path, f"expected {len(args)} values, got {len(value)}")
        return tuple(
            from_plain(v, a, json=json, path=f"{path}[{i}]")
            for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    item_hint = args[0] if args else Any
    items = [from_plain(v, item_hint, json=json, path=f"{path}[{i}]") for i, v in enumerate(value)]
    return tuple(items) if origin is tuple else items
