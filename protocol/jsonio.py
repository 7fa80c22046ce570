"""PDU records as JSON-ready maps and back, for ``dve pdu`` and test traffic.

The map names the PDU (``"pdu": "EntityState"``), holds the header and every field with
the standard's names; records are maps, bytes are hex strings. Reading it back applies
the same validation as the wire (finite floats, ranges, schema), and recomputes lengths
and counts, so a hand-edited map always gives a consistent PDU.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from dve.protocol.codec import AnyPdu
from dve.protocol.errors import EncodeError
from dve.protocol.extension import EXTENSION_PDUS, ExtensionPdu
from dve.protocol.header import PduHeader
from dve.protocol.layout import Count, Pad, Scalar
from dve.protocol.pdu_base import Pdu
from dve.protocol.pdus import STANDARD_PDUS
from dve.protocol.plain import PlainDataError, check_fields, from_plain, to_plain


class PduSpecError(ValueError):
    """A JSON PDU description that does not describe a valid PDU."""


def pdu_name(cls: type[AnyPdu]) -> str:
    """The short name used in JSON and listings: ``EntityStatePdu`` → ``EntityState``."""
    return cls.__name__.removesuffix("Pdu")


#: Every PDU class by its short name.
PDU_CLASSES: dict[str, type[AnyPdu]] = {
    pdu_name(cls): cls for cls in (*STANDARD_PDUS.values(), *EXTENSION_PDUS.values())
}


def pdu_to_json(pdu: AnyPdu) -> dict[str, Any]:
    """Every field of a PDU, counts and lengths included, as JSON-ready plain data."""
    out: dict[str, Any] = {"pdu": pdu_name(type(pdu)), "header": to_plain(pdu.header, json=True)}
    if isinstance(pdu, ExtensionPdu):
        for f in dataclasses.fields(pdu):
            if f.name != "header":
                out[f.name] = to_plain(getattr(pdu, f.name), json=True)
        return out
    for name, spec in pdu.FIELDS:
        if not isinstance(spec, Pad):
            out[name] = to_plain(getattr(pdu, name), json=True)
    for name, _ in pdu.TAILS:
        out[name] = to_plain(getattr(pdu, name), json=True)
    return out


def pdu_from_json(obj: Any) -> AnyPdu:
    """The PDU a JSON map describes; :class:`PduSpecError` names the field at fault."""
    if not isinstance(obj, dict) or not isinstance(obj.get("pdu"), str):
        raise PduSpecError('a PDU description is a map with a "pdu" name')
    name = obj["pdu"]
    cls = PDU_CLASSES.get(name)
    if cls is None:
        raise PduSpecError(f"unknown PDU {name!r}; known: {', '.join(sorted(PDU_CLASSES))}")
    fields = {k: v for k, v in obj.items() if k != "pdu"}
    try:
        header = from_plain(fields.pop("header", {}), PduHeader, json=True, path=f"{name}.header")
        if issubclass(cls, ExtensionPdu):
            kwargs = check_fields(fields, cls, json=True, path=name, skip=("header",))
            return cls(header=header, **kwargs)
        return cls(header=header, **_standard_kwargs(cls, fields, name))
    except (PlainDataError, EncodeError) as exc:
        raise PduSpecError(str(exc)) from exc


def _standard_kwargs(cls: type[Pdu], fields: dict[str, Any], name: str) -> dict[str, Any]:
    hints: dict[str, Any] = {}
    for field_name, spec in cls.FIELDS:
        if isinstance(spec, Count):
            hints[field_name] = int
        elif isinstance(spec, Scalar):
            hints[field_name] = spec.kind
        elif isinstance(spec, type):
            hints[field_name] = spec
        elif not isinstance(spec, Pad):
            hints[field_name] = str
    for field_name, tail in cls.TAILS:
        hints[field_name] = tail.hint
    unknown = set(fields) - set(hints)
    if unknown:
        raise PduSpecError(f"{name}: unknown field(s) {', '.join(sorted(unknown))}")
    return {
        key: from_plain(value, hints[key], json=True, path=f"{name}.{key}")
        for key, value in fields.items()
    }
