"""The base of every standard DIS PDU record.

A PDU is an immutable tuple of its wire values in wire order (header first), followed
by the exact bytes of each variable-length tail. Named attributes give the standard's
records (``pdu.entity_id.site``, ``pdu.location.x``). Construction validates every value
and fills the header's length and the count fields, so a PDU that exists can always be
encoded; ``replace`` makes a changed copy.
"""

from __future__ import annotations

import struct
from collections.abc import Callable
from operator import itemgetter
from typing import Any, ClassVar

from dve.protocol.errors import EncodeError, LengthMismatch, NonFiniteValue, TruncatedPdu
from dve.protocol.header import (
    DIS_VERSION,
    HEADER_SIZE,
    MAX_PDU_SIZE,
    OLDEST_READABLE_VERSION,
    PduHeader,
)
from dve.protocol.layout import (
    FINITE_CHECK_NAMES,
    Count,
    Pad,
    Scalar,
    check_raw_lengths,
    codegen_namespace,
    compile_lambda,
    field_expr,
    finite_check_source,
    first_non_finite,
    float_slots,
    raw_slots,
    value_to_flat_expr,
    width,
    wire_code,
)
from dve.protocol.tails import Tail

_HEADER_FIELDS = tuple(
    (name, Scalar(code, int, 0)) for name, code in zip(PduHeader._fields, "BBBBIHBB", strict=True)
)
_LENGTH_SLOT = PduHeader._fields.index("length")
_TYPE_SLOT = PduHeader._fields.index("pdu_type")
_FAMILY_SLOT = PduHeader._fields.index("protocol_family")


class Pdu(tuple):
    """Base class; subclasses declare ``PDU_TYPE``, ``FAMILY``, ``FIELDS`` and ``TAILS``."""

    __slots__ = ()

    PDU_TYPE: ClassVar[int]
    FAMILY: ClassVar[int]
    FIELDS: ClassVar[tuple[tuple[str, Any], ...]] = ()
    TAILS: ClassVar[tuple[tuple[str, Tail], ...]] = ()

    # Filled by __init_subclass__.
    fixed_struct: ClassVar[struct.Struct]
    field_specs: ClassVar[dict[str, Any]]
    _n_fixed: ClassVar[int]
    _flatten: ClassVar[Any]
    _finite: ClassVar[Any]
    _float_slots: ClassVar[list[int]]
    _count_slots: ClassVar[dict[str, int]]
    decode_body: ClassVar[Any]

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        fields = _HEADER_FIELDS + tuple(cls.FIELDS)
        cls.fixed_struct = struct.Struct(">" + "".join(wire_code(spec) for _, spec in fields))
        cls._n_fixed = sum(width(spec) for _, spec in fields)
        cls._float_slots = float_slots(fields)
        cls._raw_slots = raw_slots(fields)
        namespace = codegen_namespace(fields)
        cls._finite = compile_lambda(
            f"v: {finite_check_source(cls._float_slots)}", namespace
        )
        cls.field_specs = {}
        cls._count_slots = {}
        public: list[str] = []
        flat_parts: list[str] = []
        index = len(PduHeader._fields)
        for name, spec in cls.FIELDS:
            span = width(spec)
            if isinstance(spec, Count):
                cls._count_slots[spec.of] = index
                setattr(cls, name, property(itemgetter(index)))
                flat_parts.append(f"c[{spec.of!r}]")
            elif not isinstance(spec, Pad):
                public.append(name)
                cls.field_specs[name] = spec
                getter = (
                    itemgetter(index)
                    if isinstance(spec, Scalar)
                    else compile_lambda(f"v: {field_expr(spec, index)}", namespace)
                )
                setattr(cls, name, property(getter))
                flat_parts.append(value_to_flat_expr(spec, f"f[{name!r}]"))
            index += span
        for offset, (name, tail) in enumerate(cls.TAILS):
            cls.field_specs[name] = tail
            slot = cls._n_fixed + offset
            count_slot = cls._count_slots[name]
            setattr(
                cls,
                name,
                property(lambda self, t=tail, s=slot, c=count_slot: t.parse(self[s], self[c])),
            )
        cls._flatten = compile_lambda(f"h, f, c: (*h, {', '.join(flat_parts)},)", namespace)
        cls.decode_body = _make_decoder(cls)
        cls.encode = _make_encoder(cls)  # type: ignore[method-assign]

    def __new__(cls, header: PduHeader | None = None, **fields: Any) -> Pdu:
        header = PduHeader._make(header) if header is not None else PduHeader()
        values: dict[str, Any] = {}
        counts: dict[str, int] = {}
        for name, spec in cls.FIELDS:
            if isinstance(spec, Count | Pad):
                continue
            values[name] = _coerce_field(name, spec, fields.pop(name, None))
        tail_bytes: list[bytes] = []
        for name, tail in cls.TAILS:
            value = fields.pop(name, None)
            value = tail.hint() if value is None else value
            count_name = _count_field_name(cls, name)
            counts[name] = tail.count_of(value, fields.pop(count_name, None))
            tail_bytes.append(tail.encode(value))
        if fields:
            raise EncodeError(f"{cls.__name__} has no field(s) {', '.join(sorted(fields))}")
        length = cls.fixed_struct.size + sum(map(len, tail_bytes))
        if length > MAX_PDU_SIZE:
            raise EncodeError(f"{cls.__name__} of {length} bytes above the DIS maximum")
        header = header._replace(
            pdu_type=int(cls.PDU_TYPE), protocol_family=int(cls.FAMILY), length=length
        )
        flat = cls._flatten(header, values, counts)
        check_raw_lengths(flat, cls._raw_slots)
        try:
            # keep the wire values (float32 rounding, padded raw fields) so p == decode(encode(p))
            flat = cls.fixed_struct.unpack(cls.fixed_struct.pack(*flat))
        except (struct.error, OverflowError) as exc:
            raise EncodeError(f"{cls.__name__}: value out of range for its field: {exc}") from exc
        if not cls._finite(flat):
            slot = first_non_finite(flat, cls._float_slots)
            raise EncodeError(f"{cls.__name__}: non-finite float in wire slot {slot}")
        return tuple.__new__(cls, flat + tuple(tail_bytes))

    @property
    def header(self) -> PduHeader:
        return PduHeader._make(self[: len(PduHeader._fields)])

    def encode(self) -> bytes:
        """The PDU's wire bytes (the header's length was filled at construction)."""
        raise NotImplementedError  # replaced per class by a generated function

    def fields(self) -> dict[str, Any]:
        """The constructor's keyword arguments that rebuild this PDU."""
        out: dict[str, Any] = {"header": self.header}
        out.update((name, getattr(self, name)) for name in self.field_specs)
        for name, tail in self.TAILS:
            # a count that holds more than the tail says: a bit count need not be whole
            # bytes, the IFF Information Layers byte has bits of its own
            if getattr(tail, "keeps_count", False):
                out[_count_field_name(type(self), name)] = self[self._count_slots[name]]
        return out

    def replace(self, **changes: Any) -> Pdu:
        """A copy with some fields changed (lengths and counts recomputed)."""
        fields = self.fields()
        for name, _ in self.TAILS:
            count_name = _count_field_name(type(self), name)
            if name in changes and count_name not in changes:
                fields.pop(count_name, None)  # recompute the count from the new tail
        return type(self)(**{**fields, **changes})

    def __eq__(self, other: object) -> bool:
        return type(self) is type(other) and tuple.__eq__(self, other)  # type: ignore[arg-type]

    def __ne__(self, other: object) -> bool:
        return not self == other

    __hash__ = tuple.__hash__

    def __repr__(self) -> str:
        body = ", ".join(f"{k}={v!r}" for k, v in self.fields().items())
        return f"{type(self).__name__}({body})"

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickle and copy through the exact wire bytes."""
        return (_rebuild, (type(self), self.encode()))


def _rebuild(cls: type[Pdu], data: bytes) -> Pdu:
    return cls.decode_body(data)


def _count_field_name(cls: type[Pdu], tail_name: str) -> str:
    return next(
        name for name, spec in cls.FIELDS if isinstance(spec, Count) and spec.of == tail_name
    )


def _coerce_field(name: str, spec: Any, value: Any) -> Any:
    if isinstance(spec, type):
        if value is None:
            return spec()
        if isinstance(value, spec):
            return value
        try:
            return spec._make(value)
        except TypeError as exc:
            raise EncodeError(f"field {name}: {value!r} is not a {spec.__name__}") from exc
    if value is None:
        return spec.default if isinstance(spec, Scalar) else ""
    return value


def _make_encoder(cls: type[Pdu]) -> Any:
    """Generate ``encode(self)``: one ``pack`` of the fixed values plus the tails' bytes.

    When every tail is empty (the common Entity State), a struct with one trailing
    ``0s`` per tail packs the whole tuple without slicing it.
    """
    n = cls._n_fixed
    if not cls.TAILS:
        return compile_lambda("self: _pack(*self)", {"_pack": cls.fixed_struct.pack})
    empty = struct.Struct(cls.fixed_struct.format + "0s" * len(cls.TAILS))
    slots = range(n, n + len(cls.TAILS))
    any_tail = " or ".join(f"self[{i}]" for i in slots)
    tails = " + ".join(f"self[{i}]" for i in slots)
    return compile_lambda(
        f"self: _pack(*self[:{n}]) + {tails} if {any_tail} else _pack_empty(*self)",
        {"_pack": cls.fixed_struct.pack, "_pack_empty": empty.pack},
    )


def make_fast_decoder(cls: type[Pdu], checked: Callable[[Any], Any]) -> Any:
    """Generate ``decode(view)`` for the common case, one call from bytes to record: a PDU
    of exactly the fixed size, a readable version, a length field that agrees, finite
    floats and (where the class has tails) all counts zero. Anything else (another PDU
    type too) goes to ``checked``: the full path that names the exact error, so error
    classes never change.
    """
    size = cls.fixed_struct.size
    n_tails = len(cls.TAILS)
    unpack = struct.Struct(cls.fixed_struct.format + "0s" * n_tails).unpack_from
    counts = "".join(f" and not v[{cls._count_slots[name]}]" for name, _ in cls.TAILS)
    namespace = {"_unpack": unpack, "_tn": tuple.__new__, "_cls": cls, "_checked": checked,
                 **FINITE_CHECK_NAMES}
    versions = f"{OLDEST_READABLE_VERSION} <= v[0] <= {DIS_VERSION}"  # READABLE_VERSIONS
    finite = finite_check_source(cls._float_slots)
    lines = [
        "def decode(view):",
        f"    if len(view) == {size}:",
        "        v = _unpack(view)",
        f"        if v[5] == {size} and v[2] == {int(cls.PDU_TYPE)} and ({versions}){counts}"
        f" and {finite}:",
        "            return _tn(_cls, v)",
        "    return _checked(view)",
    ]
    exec("\n".join(lines), namespace)  # generated from the class's own layout
    return namespace["decode"]


def _make_decoder(cls: type[Pdu]) -> Any:
    """Generate ``decode_body(view)`` for a PDU whose header was already checked."""
    size = cls.fixed_struct.size
    namespace: dict[str, Any] = {
        "_unpack": cls.fixed_struct.unpack_from,
        "_tn": tuple.__new__,
        "_cls": cls,
        "_slots": cls._float_slots,
        **FINITE_CHECK_NAMES,
        "_first": first_non_finite,
        "NonFiniteValue": NonFiniteValue,
        "LengthMismatch": LengthMismatch,
        "TruncatedPdu": TruncatedPdu,
    }
    lines = [
        "def decode_body(view):",
        "    n = len(view)",
        f"    if n < {size}:",
        f"        raise TruncatedPdu(f'{cls.__name__} needs {size} bytes, PDU has {{n}}')",
        "    v = _unpack(view)",
        f"    if not {finite_check_source(cls._float_slots)}:",
        f"        raise NonFiniteValue(f'{cls.__name__}: NaN or infinity in wire slot '"
        "f'{_first(v, _slots)}')",
    ]
    if not cls.TAILS:
        lines += [
            f"    if n != {size}:",
            f"        raise LengthMismatch(f'{cls.__name__} is {size} bytes, PDU has {{n}}')",
            "    return _tn(_cls, v)",
        ]
    else:
        # Fast path: every count zero and nothing after the fixed part. Unpacking with one
        # trailing "0s" per tail yields the empty tails too, so the tuple needs no copy.
        n_tails = len(cls.TAILS)
        with_empty = struct.Struct(cls.fixed_struct.format + "0s" * n_tails)
        namespace["_unpack"] = with_empty.unpack_from
        counts = [f"v[{cls._count_slots[name]}]" for name, _ in cls.TAILS]
        lines += [
            f"    if n == {size} and not ({' or '.join(counts)}):",
            "        return _tn(_cls, v)",
            f"    v = v[:{cls._n_fixed}]",
            f"    off = {size}",
        ]
        names = []
        for i, ((_, tail), count) in enumerate(zip(cls.TAILS, counts, strict=True)):
            namespace[f"_tail{i}"] = tail.decode
            lines.append(f"    t{i}, off = _tail{i}(view, off, {count}) if {count} else (b'', off)")
            names.append(f"t{i}")
        lines += [
            "    if off != n:",
            f"        raise LengthMismatch(f'{cls.__name__} fields end at {{off}}, PDU has {{n}}')",
            f"    return _tn(_cls, v + ({', '.join(names)},))",
        ]
    exec("\n".join(lines), namespace)  # generated from the class's own layout
    return staticmethod(namespace["decode_body"])


__all__ = ["HEADER_SIZE", "Pdu"]
