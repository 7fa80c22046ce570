"""The logic of ``dve pdu``: decode captures, raw files and hex into reports; encode specs.

Pure functions over bytes and plain data (the command line reads the files and prints),
so the same reports are testable without a terminal.
"""

from __future__ import annotations

import json
import re
import struct
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any

from dve.protocol.bundle import DEFAULT_BUNDLE_SIZE, bundle
from dve.protocol.errors import CaptureError, ProtocolError
from dve.protocol.header import HEADER_SIZE, MAX_PDU_SIZE, PduHeader
from dve.protocol.jsonio import PduSpecError, pdu_from_json, pdu_name, pdu_to_json
from dve.protocol.lenient import Decoded, Forgiven, Item, Leniency, UnknownPdu, read_datagram
from dve.protocol.pcap import is_capture, read_udp_payloads

#: Keys of a ``decode --json`` line that describe where a PDU came from, not the PDU.
META_KEYS = frozenset({"frame", "time", "src", "dst", "offset"})


@dataclass
class Datagram:
    """One datagram of the input with where it came from."""

    data: bytes
    frame: int | None = None
    time: float | None = None
    src: str | None = None
    dst: str | None = None


@dataclass
class DecodeSummary:
    """Counts at the end of a decode run."""

    pdus: Counter[str] = field(default_factory=Counter)
    rejected: Counter[str] = field(default_factory=Counter)
    #: What the lenient read forgave, by warning name (see :mod:`.lenient`).
    leniency: Leniency = field(default_factory=Leniency)
    skipped_packets: dict[str, int] = field(default_factory=dict)
    input_error: str | None = None

    def as_json(self) -> dict[str, Any]:
        return {
            "summary": {
                "pdus": dict(self.pdus),
                "rejected": dict(self.rejected),
                "warnings": dict(self.leniency.counts),
                "skipped_packets": self.skipped_packets,
                "input_error": self.input_error,
            }
        }

    def lines(self) -> list[str]:
        out = [f"{sum(self.pdus.values())} PDUs decoded, {sum(self.rejected.values())} rejected"]
        out += [f"  {name:<18} {count}" for name, count in sorted(self.pdus.items())]
        out += [
            f"  rejected {reason:<12} {count}" for reason, count in sorted(self.rejected.items())
        ]
        out += [
            f"  warning {name:<13} {count}"
            for name, count in sorted(self.leniency.counts.items())
        ]
        out += [
            f"  skipped packets: {reason} {count}" for reason, count in self.skipped_packets.items()
        ]
        if self.input_error:
            out.append(f"  input damaged: {self.input_error}")
        return out


class InputError(ValueError):
    """Input that is neither a capture, nor hex text, nor a raw PDU stream."""


def read_datagrams(data: bytes, *, hex_text: bool, summary: DecodeSummary) -> list[Datagram]:
    """The datagrams of a capture, of hex text (one datagram a line) or of a raw PDU stream."""
    if hex_text:
        return _hex_datagrams(data)
    if is_capture(data):
        try:
            result = read_udp_payloads(data)
        except CaptureError as exc:
            raise InputError(str(exc)) from exc
        summary.skipped_packets = dict(result.skipped)
        summary.input_error = result.error
        return [
            Datagram(
                r.payload, r.frame, r.timestamp, f"{r.src}:{r.src_port}", f"{r.dst}:{r.dst_port}"
            )
            for r in result.records
        ]
    return _stream_datagrams(data)


def _hex_datagrams(data: bytes) -> list[Datagram]:
    out: list[Datagram] = []
    for number, line in enumerate(data.decode("latin-1").splitlines(), 1):
        text = re.sub(r"[\s:]", "", line.split("#", 1)[0])
        if not text:
            continue
        try:
            out.append(Datagram(bytes.fromhex(text), frame=number))
        except ValueError as exc:
            raise InputError(f"line {number}: not hex digits") from exc
    return out


def _stream_datagrams(data: bytes) -> list[Datagram]:
    """Split a raw file of back-to-back PDUs into datagram-sized runs by their lengths.

    Damage (a length that cannot be right) ends the walk: the rest goes out as one
    datagram, which the decoder then rejects and counts.
    """
    out: list[Datagram] = []
    offset = 0
    start = 0
    while offset < len(data):
        if len(data) - offset < HEADER_SIZE:
            break
        (length,) = struct.unpack_from(">H", data, offset + 8)
        if length < HEADER_SIZE or offset + length > len(data):
            break
        if offset + length - start > MAX_PDU_SIZE:
            out.append(Datagram(data[start:offset]))
            start = offset
        offset += length
    if start < offset:
        out.append(Datagram(data[start:offset]))
    if offset < len(data):
        out.append(Datagram(data[offset:]))
    return out


Shown = Item | Forgiven


def decode_datagrams(
    datagrams: Iterable[Datagram], summary: DecodeSummary
) -> Iterator[tuple[Datagram, int, Shown]]:
    """Each PDU (or the error that rejected it) with its datagram and offset, then what
    reading the datagram forgave; counts as it goes.

    Reading is lenient (:mod:`.lenient`): each PDU stands or falls alone, trailing bytes,
    a Length field the layout contradicts and a missing last padding are warnings, and a
    type dve does not implement is counted as "unknown type N", not rejected.
    """
    for datagram in datagrams:
        read = read_datagram(datagram.data, summary.leniency)
        for part in read.parts:
            item = part.item
            if isinstance(item, ProtocolError):
                summary.rejected[item.reason] += 1
            else:
                summary.pdus[shown_name(item)] += 1
            yield datagram, part.offset, item
        for forgiven in read.forgiven:
            yield datagram, forgiven.offset, forgiven


def shown_name(pdu: Decoded) -> str:
    """The name a PDU is shown and counted under."""
    return pdu.name if isinstance(pdu, UnknownPdu) else pdu_name(type(pdu))


def describe(datagram: Datagram, offset: int, item: Shown) -> str:
    """One human line: where it came from, then the PDU's non-default fields."""
    where = []
    if datagram.frame is not None:
        where.append(f"#{datagram.frame}")
    if datagram.time is not None:
        where.append(f"{datagram.time:.6f}")
    if datagram.src:
        where.append(f"{datagram.src}→{datagram.dst}")
    where.append(f"+{offset}")
    prefix = " ".join(where)
    if isinstance(item, ProtocolError):
        return f"{prefix} REJECTED {item.reason}: {item}"
    if isinstance(item, Forgiven):
        return f"{prefix} WARNING {item.name}: {item.detail}"
    if isinstance(item, UnknownPdu):
        head = item.header
        return (f"{prefix} {item.name} family={head.protocol_family} ex={head.exercise_id} "
                f"len={head.length} body={len(item.body)} bytes")
    fields = pdu_to_json(item)
    name = fields.pop("pdu")
    header = fields.pop("header")
    shown = " ".join(f"{k}={_compact(v)}" for k, v in fields.items() if _non_default(v))
    return f"{prefix} {name} ex={header['exercise_id']} len={header['length']} {shown}".rstrip()


def as_json_line(datagram: Datagram, offset: int, item: Shown) -> dict[str, Any]:
    """One JSON object: where it came from plus every field (or the rejection, or the
    warning); an unknown type gives its header and its body in hex."""
    meta: dict[str, Any] = {"frame": datagram.frame, "time": datagram.time}
    if datagram.src:
        meta.update(src=datagram.src, dst=datagram.dst)
    meta["offset"] = offset
    if isinstance(item, ProtocolError):
        return {**meta, "error": item.reason, "message": str(item)}
    if isinstance(item, Forgiven):
        return {**meta, "warning": item.name, "message": item.detail}
    if isinstance(item, UnknownPdu):
        return {**meta, "pdu": item.name, "header": item.header._asdict(),
                "body": item.body.hex()}
    return {**meta, **pdu_to_json(item)}


def _non_default(value: Any) -> bool:
    if isinstance(value, dict):
        return any(_non_default(v) for v in value.values())
    if isinstance(value, list):
        return bool(value)
    if isinstance(value, str):
        return value.strip("0") != ""
    return bool(value)


def _compact(value: Any) -> str:
    if isinstance(value, dict):
        return "(" + ",".join(_compact(v) for v in value.values()) + ")"
    if isinstance(value, list):
        return "[" + ",".join(_compact(v) for v in value) + "]"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def parse_spec(text: str) -> list[Decoded]:
    """PDUs from a JSON spec: one map, a list of maps, or JSON lines (``decode --json`` output).

    Lines that carry a rejection, a warning or the summary are ignored, and a PDU of an
    unknown type is written back from its header and body, so decode output feeds
    straight back in.
    """
    text = text.strip()
    if not text:
        raise PduSpecError("empty spec")
    try:
        loaded = json.loads(text)
        items = loaded if isinstance(loaded, list) else [loaded]
    except json.JSONDecodeError:
        try:
            items = [json.loads(line) for line in text.splitlines() if line.strip()]
        except json.JSONDecodeError as exc:
            raise PduSpecError(f"not JSON: {exc}") from exc
    pdus: list[Decoded] = []
    for index, item in enumerate(items):
        if isinstance(item, dict) and ({"summary", "error", "warning"} & item.keys()):
            continue
        if not isinstance(item, dict):
            raise PduSpecError(f"item {index}: a PDU description is a map")
        fields = {k: v for k, v in item.items() if k not in META_KEYS}
        try:
            pdus.append(_unknown_from_json(fields) if "body" in fields else pdu_from_json(fields))
        except PduSpecError as exc:
            raise PduSpecError(f"item {index}: {exc}") from exc
    return pdus


def _unknown_from_json(fields: dict[str, Any]) -> UnknownPdu:
    """An unknown type's PDU from its ``decode --json`` line: ``header`` and ``body`` hex."""
    try:
        pdu = UnknownPdu(PduHeader(**fields["header"]), bytes.fromhex(fields["body"]))
        pdu.encode()  # every header value fits its field
    except (KeyError, TypeError, ValueError, struct.error) as exc:
        raise PduSpecError(f"unknown-type PDU needs a header map and body hex: {exc}") from exc
    return pdu


def encode_spec(pdus: list[Decoded], max_size: int = DEFAULT_BUNDLE_SIZE) -> list[bytes]:
    """The datagrams (bundles of at most ``max_size`` bytes) that carry the PDUs in order."""
    return bundle((pdu.encode() for pdu in pdus), max_size)
