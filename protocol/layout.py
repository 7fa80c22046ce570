"""Declarative wire layouts compiled into fast codecs.

A layout is a list of ``(name, spec)`` pairs. Records (small value types such as an
Entity Identifier) are NamedTuples; a PDU is a flat tuple of every wire value, so that
decoding is one ``struct.unpack_from`` plus a tuple, and encoding one ``struct.pack``.
Nested records are built on attribute access. The codec functions are generated once per
layout (as :mod:`dataclasses` does) because a per-field Python loop would cost more than
the whole packing.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

from dve.protocol.errors import EncodeError

_tuple_new = tuple.__new__


@dataclass(frozen=True)
class Scalar:
    """One fixed-size wire value: an integer, a float or a raw byte string."""

    code: str
    kind: type
    default: Any

    @property
    def size(self) -> int:
        return struct.calcsize(">" + self.code)


@dataclass(frozen=True)
class Text:
    """A fixed-size NUL-padded character field (Latin-1) held as ``str`` in records."""

    length: int

    @property
    def code(self) -> str:
        return f"{self.length}s"


@dataclass(frozen=True)
class Pad:
    """Zero padding that carries no value."""

    length: int

    @property
    def code(self) -> str:
        return f"{self.length}x"


@dataclass(frozen=True)
class Count:
    """A count field derived from a variable-length tail (never set by hand)."""

    scalar: Scalar
    of: str

    @property
    def code(self) -> str:
        return self.scalar.code


U8 = Scalar("B", int, 0)
U16 = Scalar("H", int, 0)
U32 = Scalar("I", int, 0)
U64 = Scalar("Q", int, 0)
I32 = Scalar("i", int, 0)
F32 = Scalar("f", float, 0.0)
F64 = Scalar("d", float, 0.0)


def raw(length: int) -> Scalar:
    """A fixed-size opaque byte field."""
    return Scalar(f"{length}s", bytes, bytes(length))


def text_to_wire(value: str, length: int) -> bytes:
    """Encode a character field, refusing what does not fit instead of cutting it."""
    try:
        data = value.encode("latin-1")
    except (UnicodeEncodeError, AttributeError) as exc:
        raise EncodeError(f"text {value!r} is not Latin-1") from exc
    if len(data) > length:
        raise EncodeError(f"text {value!r} longer than {length} bytes")
    return data.ljust(length, b"\0")


def text_from_wire(data: bytes) -> str:
    """Decode a character field; Latin-1 maps every byte, so this cannot fail."""
    return data.split(b"\0", 1)[0].decode("latin-1")


class RecordLayout:
    """The wire form of one NamedTuple record type, with generated flat converters."""

    registry: ClassVar[dict[type, RecordLayout]] = {}

    def __init__(self, cls: type, fields: Sequence[tuple[str, Any]], packed: bool = False) -> None:
        if tuple(cls._fields) != tuple(name for name, spec in fields if not isinstance(spec, Pad)):
            raise TypeError(f"layout of {cls.__name__} does not list its fields in order")
        self.cls = cls
        self.fields = list(fields)
        self.code = "".join(wire_code(spec) for _, spec in fields)
        self.size = struct.calcsize(">" + self.code)
        self.packed = packed
        if packed:
            self._prepare_packing()
        self.width = 1 if packed else sum(width(spec) for _, spec in fields)
        self.float_slots = [] if packed else float_slots(fields)
        self.raw_slots = [] if packed else raw_slots(fields)
        self.plain = not packed and all(isinstance(spec, Scalar | Pad) for _, spec in fields)
        RecordLayout.registry[cls] = self
        namespace = codegen_namespace(fields)
        namespace[f"_C_{cls.__name__}"] = cls
        if packed:
            namespace[f"_U_{cls.__name__}"] = self.unpack_int
            namespace[f"_K_{cls.__name__}"] = self.pack_int
        self.from_flat: Callable[[tuple], Any] = compile_lambda(
            f"v: {field_expr(cls, 0)}", namespace
        )
        self.to_flat: Callable[[Any], tuple] = compile_lambda(
            f"r: ({value_to_flat_expr(cls, 'r')},)", namespace
        )


    def _prepare_packing(self) -> None:
        """Carry the record as one big-endian unsigned integer of its size on the wire.

        One struct field instead of several makes the Entity State codec faster (struct's
        cost grows with the field count); the parts are split out only when read.
        """
        codes = {1: "B", 2: "H", 4: "I", 8: "Q"}
        if self.size not in codes or not all(
            isinstance(spec, Scalar) and spec.kind is int and spec.code in "BHIQ"
            for _, spec in self.fields
        ):
            raise TypeError(f"{self.cls.__name__} cannot be packed into one integer")
        shift = 8 * self.size
        self.parts: list[tuple[int, int]] = []  # (shift, mask) per field
        for _, spec in self.fields:
            shift -= 8 * spec.size
            self.parts.append((shift, (1 << (8 * spec.size)) - 1))
        self.code = codes[self.size]

    def unpack_int(self, value: int) -> Any:
        return _tuple_new(self.cls, tuple((value >> s) & m for s, m in self.parts))

    def pack_int(self, record: Any) -> int:
        packed = 0
        for (name, _), (shift, mask), part in zip(self.fields, self.parts, record, strict=True):
            if not isinstance(part, int) or not 0 <= part <= mask:
                raise EncodeError(f"{self.cls.__name__}.{name}: {part!r} outside 0..{mask}")
            packed |= part << shift
        return packed


def record(*fields: tuple[str, Any], packed: bool = False) -> Callable[[type], type]:
    """Class decorator that attaches a wire layout to a NamedTuple record."""

    def attach(cls: type) -> type:
        RecordLayout(cls, fields, packed)
        return cls

    return attach


def layout_of(cls: type) -> RecordLayout:
    return RecordLayout.registry[cls]


def wire_code(spec: Any) -> str:
    """The struct format of one field (a nested record contributes its whole layout)."""
    return layout_of(spec).code if isinstance(spec, type) else spec.code


def width(spec: Any) -> int:
    """How many flat values a field contributes."""
    if isinstance(spec, Pad):
        return 0
    if isinstance(spec, type):
        return layout_of(spec).width
    return 1


def float_slots(fields: Sequence[tuple[str, Any]], base: int = 0) -> list[int]:
    """Flat indices of every float value, for the finite check."""
    slots: list[int] = []
    index = base
    for _, spec in fields:
        if isinstance(spec, type):
            if not layout_of(spec).packed:
                slots.extend(float_slots(layout_of(spec).fields, index))
        elif isinstance(spec, Scalar) and spec.kind is float:
            slots.append(index)
        index += width(spec)
    return slots


def raw_slots(fields: Sequence[tuple[str, Any]], base: int = 0) -> list[tuple[int, int]]:
    """(flat index, size) of every raw byte field, for the too-long check."""
    slots: list[tuple[int, int]] = []
    index = base
    for _, spec in fields:
        if isinstance(spec, type):
            if not layout_of(spec).packed:
                slots.extend(raw_slots(layout_of(spec).fields, index))
        elif isinstance(spec, Scalar) and spec.kind is bytes:
            slots.append((index, spec.size))
        index += width(spec)
    return slots


def check_raw_lengths(values: Sequence[Any], slots: Sequence[tuple[int, int]]) -> None:
    """Refuse a raw byte value longer than its field (struct would cut it silently)."""
    for index, size in slots:
        value = values[index]
        if isinstance(value, bytes | bytearray | memoryview) and len(value) > size:
            raise EncodeError(f"{len(value)} bytes for a {size}-byte field")


def codegen_namespace(fields: Sequence[tuple[str, Any]]) -> dict[str, Any]:
    """Globals for generated code: helpers plus every record class the fields nest."""
    names: dict[str, Any] = {
        "_tn": _tuple_new,
        "_text": text_from_wire,
        "_untext": text_to_wire,
        **FINITE_CHECK_NAMES,
    }
    for _, spec in fields:
        if isinstance(spec, type):
            inner = layout_of(spec)
            names[f"_C_{spec.__name__}"] = spec
            if inner.packed:
                names[f"_U_{spec.__name__}"] = inner.unpack_int
                names[f"_K_{spec.__name__}"] = inner.pack_int
            names.update(codegen_namespace(inner.fields))
    return names


def field_expr(spec: Any, index: int) -> str:
    """Expression for one field's record value from flat values ``v``."""
    if isinstance(spec, type):
        inner = layout_of(spec)
        if inner.packed:
            return f"_U_{spec.__name__}(v[{index}])"
        if inner.plain:
            return f"_tn(_C_{spec.__name__}, v[{index}:{index + inner.width}])"
        return f"_tn(_C_{spec.__name__}, ({_field_exprs(inner.fields, index)},))"
    if isinstance(spec, Text):
        return f"_text(v[{index}])"
    return f"v[{index}]"


def _field_exprs(fields: Sequence[tuple[str, Any]], base: int) -> str:
    parts: list[str] = []
    index = base
    for _, spec in fields:
        if not isinstance(spec, Pad):
            parts.append(field_expr(spec, index))
        index += width(spec)
    return ", ".join(parts)


def value_to_flat_expr(spec: Any, expr: str) -> str:
    """Expression (a starred list fragment) flattening a field value ``expr``."""
    if isinstance(spec, type):
        inner = layout_of(spec)
        if inner.packed:
            return f"_K_{spec.__name__}({expr})"
        return f"*{expr}" if inner.plain else _to_flat_expr(inner, expr)
    if isinstance(spec, Text):
        return f"_untext({expr}, {spec.length})"
    return expr


def _to_flat_expr(layout: RecordLayout, expr: str) -> str:
    if layout.plain:
        return f"*{expr}"
    return ", ".join(
        value_to_flat_expr(spec, f"{expr}.{name}")
        for name, spec in layout.fields
        if not isinstance(spec, Pad)
    )


def compile_lambda(source: str, namespace: dict[str, Any]) -> Any:
    """Compile ``lambda <source>``; the source is generated from our own layouts only."""
    return eval(f"lambda {source}", namespace)


def finite_check_source(slots: Sequence[int]) -> str:
    """A boolean expression that is true when every float slot of ``v`` is finite.

    ``0.0 * x`` is 0 for every finite x and NaN for NaN or ±inf, so ``0.0 * sum(...)`` of
    each run of adjacent float slots tests them all in one C-level call per run (several
    times faster than ``math.isfinite`` per value). A sum can overflow to infinity only
    when doubles near 1.8e308 meet; then the exact per-value test decides, so no finite
    value is ever refused.
    """
    if not slots:
        return "True"
    ordered = sorted(slots)
    runs: list[str] = []
    start = end = ordered[0]
    for slot in [*ordered[1:], None]:
        if slot == end + 1:
            end = slot
            continue
        runs.append(f"_sum(v[{start}:{end + 1}])" if end > start else f"v[{start}]")
        if slot is not None:
            start = end = slot
    exact = ", ".join(str(slot) for slot in ordered)
    return f"(0.0 * ({' + '.join(runs)}) == 0.0 or _all_finite(v, ({exact},)))"


def all_finite(values: Sequence[Any], slots: Sequence[int]) -> bool:
    """The exact test behind :func:`finite_check_source`'s fast one."""
    return all(math.isfinite(values[i]) for i in slots)


#: The globals that :func:`finite_check_source`'s expression uses.
FINITE_CHECK_NAMES = {"_sum": sum, "_all_finite": all_finite}


def first_non_finite(values: Sequence[Any], slots: Sequence[int]) -> int:
    """Index of the first non-finite float slot, for the error message."""
    return next(i for i in slots if not math.isfinite(values[i]))
