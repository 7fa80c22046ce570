"""Packet captures (pcap and pcapng): read UDP payloads out, write DIS datagrams in.

Sans-I/O on purpose: bytes in, records out, so ``dve pdu decode``, a replay tool and the
tests share one parser without files, sockets or clocks.

Reading walks the capture's framing (pcap records, pcapng blocks), then each packet's
link layer, IPv4/IPv6 and UDP.  A packet that is not a whole, unfragmented UDP datagram
is not an error: it is skipped and counted under a reason (the ``SKIP_*`` constants).
Checksums are not verified, because a capture taken on the sending host usually shows the
unfinished checksums of checksum offload.

Damage policy: damage to the *framing* (bad magic, a block or record that runs past the
end, a truncated record header, an absurd length) raises :class:`CaptureError` — naming
the byte offset — when it comes before the first packet record.  Once a packet record has
been read, the reader stops at the damage and returns what came before it, with the
message in :attr:`CaptureReadResult.error`, since a capture cut short by a killed tcpdump
is the common case and its packets are still good.  ``strict=True`` raises instead.
No other exception type leaves :func:`read_udp_payloads`.

Writing produces a classic little-endian microsecond pcap whose packets are whole
Ethernet/IPv4/UDP frames with correct checksums, so Wireshark shows them as DIS.
"""

from __future__ import annotations

import ipaddress
import math
import struct
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

from dve.protocol.errors import CaptureError

# Link-layer header types (https://www.tcpdump.org/linktypes.html).
LINKTYPE_NULL = 0
LINKTYPE_ETHERNET = 1
LINKTYPE_RAW_12 = 12
LINKTYPE_RAW_14 = 14
LINKTYPE_RAW = 101
LINKTYPE_LOOP = 108
LINKTYPE_LINUX_SLL = 113
LINKTYPE_IPV4 = 228
LINKTYPE_IPV6 = 229
LINKTYPE_LINUX_SLL2 = 276

# Reasons a packet is skipped (keys of CaptureReadResult.skipped).
SKIP_NOT_IP = "not_ip"
SKIP_NOT_UDP = "not_udp"
SKIP_FRAGMENT = "fragment"
SKIP_TRUNCATED = "truncated"
SKIP_BAD_IP = "bad_ip"
SKIP_BAD_UDP = "bad_udp"
SKIP_UNSUPPORTED_LINKTYPE = "unsupported_linktype"
SKIP_UNKNOWN_INTERFACE = "unknown_interface"

#: The largest UDP payload one IPv4 datagram carries (65535 - 20 - 8).
MAX_UDP_PAYLOAD = 65507
#: Records longer than this are damage, not packets (Wireshark's limit for ordinary links).
MAX_RECORD_BYTES = 262144

_PCAP_MAGICS: dict[bytes, tuple[str, int]] = {
    b"\xd4\xc3\xb2\xa1": ("<", 1_000_000),
    b"\xa1\xb2\xc3\xd4": (">", 1_000_000),
    b"\x4d\x3c\xb2\xa1": ("<", 1_000_000_000),
    b"\xa1\xb2\x3c\x4d": (">", 1_000_000_000),
}
_PCAPNG_SHB = b"\x0a\x0d\x0d\x0a"
_PCAPNG_BOMS: dict[bytes, str] = {b"\x4d\x3c\x2b\x1a": "<", b"\x1a\x2b\x3c\x4d": ">"}

_BLOCK_SHB = 0x0A0D0D0A
_BLOCK_IDB = 1
_BLOCK_OPB = 2
_BLOCK_SPB = 3
_BLOCK_EPB = 6
_OPT_END = 0
_OPT_IF_TSRESOL = 9
_OPT_IF_TSOFFSET = 14

_ETHERTYPE_IPV4 = 0x0800
_ETHERTYPE_IPV6 = 0x86DD
_VLAN_TPIDS = frozenset({0x8100, 0x88A8, 0x9100})
_AF_INET = 2
_AF_INET6 = frozenset({10, 24, 28, 30})  # Linux, NetBSD/OpenBSD, FreeBSD, Darwin
_IPPROTO_UDP = 17
_IPV6_SKIPPABLE = frozenset({0, 43, 60})  # hop-by-hop, routing, destination options
_IPV6_AH = 51
_IPV6_FRAGMENT = 44

_U16 = struct.Struct(">H")
_UDP = struct.Struct(">HHH")

# A decoded datagram (src, src_port, dst, dst_port, payload), or the reason it was skipped.
_Decoded = tuple[str, int, str, int, bytes] | str


@dataclass(frozen=True, slots=True)
class UdpRecord:
    """One UDP datagram found in a capture."""

    #: Seconds since the epoch, or None where the capture records no time (pcapng SPB).
    timestamp: float | None
    src: str
    src_port: int
    dst: str
    dst_port: int
    payload: bytes
    #: 1-based packet number in the capture, as Wireshark numbers frames.
    frame: int = 0


@dataclass(slots=True)
class CaptureReadResult:
    """What a capture held: its UDP datagrams, what was skipped and why, and any damage."""

    #: "pcap" or "pcapng".
    format: str
    records: list[UdpRecord] = field(default_factory=list)
    #: Packets that are not whole UDP datagrams, counted by reason (the SKIP_* constants).
    skipped: dict[str, int] = field(default_factory=dict)
    #: Packet records read, UDP or not.
    packets: int = 0
    #: Where reading stopped at damage after some packets were read; None for a whole file.
    error: str | None = None
    error_offset: int | None = None

    @property
    def payloads(self) -> list[bytes]:
        """The UDP payloads alone, in capture order."""
        return [record.payload for record in self.records]


class _Damage(Exception):
    """Internal: broken framing at a byte offset; turned into CaptureError or result.error."""

    def __init__(self, offset: int, message: str) -> None:
        super().__init__(f"{message} (at byte offset {offset})")
        self.offset = offset


def is_capture(data: bytes) -> bool:
    """True when ``data`` starts like a pcap or pcapng file (so tools can sniff input)."""
    head = bytes(data[:12])
    if head[:4] in _PCAP_MAGICS:
        return True
    return head[:4] == _PCAPNG_SHB and head[8:12] in _PCAPNG_BOMS


def read_udp_payloads(data: bytes, *, strict: bool = False) -> CaptureReadResult:
    """Read every UDP datagram in a pcap or pcapng capture held in memory.

    Raises :class:`CaptureError` for a file that is not a capture or whose framing breaks
    before the first packet record (or anywhere, with ``strict``); see the module doc.
    """
    data = bytes(data)
    if data[:4] in _PCAP_MAGICS:
        collector = _Collector("pcap")
        reader = _read_pcap
    elif data[:4] == _PCAPNG_SHB:
        collector = _Collector("pcapng")
        reader = _read_pcapng
    else:
        raise CaptureError(
            f"not a pcap or pcapng capture: magic {data[:4].hex() or '(empty)'} at byte offset 0"
        )
    try:
        reader(data, collector)
    except _Damage as damage:
        if strict or collector.packets == 0:
            raise CaptureError(str(damage)) from None
        collector.result.error = str(damage)
        collector.result.error_offset = damage.offset
    return collector.finish()


class _Collector:
    """Turns packet records into UdpRecords and skip counts."""

    def __init__(self, fmt: str) -> None:
        self.result = CaptureReadResult(fmt)
        self.skipped: Counter[str] = Counter()
        self.packets = 0

    def packet(self, linktype: int, buf: bytes, start: int, end: int, ts: float | None) -> None:
        """Decode one captured frame ``buf[start:end]``."""
        self.packets += 1
        decoded = _decode_link(linktype, buf, start, end)
        if isinstance(decoded, str):
            self.skipped[decoded] += 1
        else:
            self.result.records.append(UdpRecord(ts, *decoded, frame=self.packets))

    def skip(self, reason: str) -> None:
        """Count a packet record that cannot be decoded at all."""
        self.packets += 1
        self.skipped[reason] += 1

    def finish(self) -> CaptureReadResult:
        """The result, with counts as a plain dict."""
        self.result.skipped = dict(self.skipped)
        self.result.packets = self.packets
        return self.result


# --- framing -------------------------------------------------------------------------------


def _read_pcap(data: bytes, out: _Collector) -> None:
    """Classic pcap: a 24-byte global header, then 16-byte record headers and frames."""
    size = len(data)
    if size < 24:
        raise _Damage(0, f"pcap global header truncated: {size} of 24 bytes")
    order, units = _PCAP_MAGICS[data[:4]]
    major, _minor, _zone, _sigfigs, _snaplen, network = struct.unpack_from(
        order + "HHiIII", data, 4
    )
    if major != 2:
        raise _Damage(4, f"unsupported pcap version {major}")
    linktype = network & 0xFFFF  # the upper bits carry FCS information
    record = struct.Struct(order + "IIII")
    pos = 24
    while pos < size:
        if size - pos < record.size:
            raise _Damage(pos, f"pcap record header truncated: {size - pos} of 16 bytes")
        sec, frac, incl_len, _orig_len = record.unpack_from(data, pos)
        if incl_len > MAX_RECORD_BYTES:
            raise _Damage(pos, f"pcap record length {incl_len} is absurd")
        body = pos + record.size
        if incl_len > size - body:
            raise _Damage(
                pos, f"pcap record of {incl_len} bytes runs past the end ({size - body} left)"
            )
        out.packet(linktype, data, body, body + incl_len, sec + frac / units)
        pos = body + incl_len


@dataclass(slots=True)
class _Interface:
    """What a pcapng Interface Description Block says about its packets."""

    linktype: int
    snaplen: int
    ticks_per_second: int = 1_000_000
    offset_s: int = 0

    def timestamp(self, ticks: int) -> float:
        """Seconds since the epoch for a 64-bit tick count, exact to float precision."""
        whole, part = divmod(ticks, self.ticks_per_second)
        return float(whole + self.offset_s) + part / self.ticks_per_second


def _read_pcapng(data: bytes, out: _Collector) -> None:
    """pcapng: a sequence of sections, each an SHB (fixing byte order) and its blocks."""
    size = len(data)
    pos = 0
    order = ">"
    interfaces: list[_Interface] = []
    while pos < size:
        if size - pos < 12:
            raise _Damage(pos, f"pcapng block truncated: {size - pos} bytes left, 12 needed")
        if data[pos : pos + 4] == _PCAPNG_SHB:
            bom = data[pos + 8 : pos + 12]
            if bom not in _PCAPNG_BOMS:
                raise _Damage(pos + 8, f"pcapng byte-order magic {bom.hex()} is not valid")
            order = _PCAPNG_BOMS[bom]
            interfaces = []
        block_type, block_len = struct.unpack_from(order + "II", data, pos)
        if block_len < 12 or block_len % 4:
            raise _Damage(pos, f"pcapng block length {block_len} is absurd")
        if block_len > size - pos:
            raise _Damage(
                pos, f"pcapng block of {block_len} bytes runs past the end ({size - pos} left)"
            )
        (trailer,) = struct.unpack_from(order + "I", data, pos + block_len - 4)
        if trailer != block_len:
            raise _Damage(pos, f"pcapng block length {block_len} disagrees with trailer {trailer}")
        body, end = pos + 8, pos + block_len - 4
        if block_type == _BLOCK_SHB:
            _check_shb(data, order, pos, body, end)
        elif block_type == _BLOCK_IDB:
            interfaces.append(_parse_idb(data, order, pos, body, end))
        elif block_type in (_BLOCK_EPB, _BLOCK_OPB):
            _read_epb(data, order, pos, body, end, block_type, interfaces, out)
        elif block_type == _BLOCK_SPB:
            _read_spb(data, order, pos, body, end, interfaces, out)
        pos += block_len  # any other block type is skipped whole


def _check_shb(data: bytes, order: str, pos: int, body: int, end: int) -> None:
    """Validate a Section Header Block: its fixed part and major version 1."""
    if end - body < 16:
        raise _Damage(pos, "pcapng section header block too short")
    (major,) = struct.unpack_from(order + "H", data, body + 4)
    if major != 1:
        raise _Damage(pos, f"unsupported pcapng version {major}")


def _parse_idb(data: bytes, order: str, pos: int, body: int, end: int) -> _Interface:
    """An Interface Description Block: link type, snap length, timestamp resolution/offset."""
    if end - body < 8:
        raise _Damage(pos, "pcapng interface description block too short")
    linktype, _reserved, snaplen = struct.unpack_from(order + "HHI", data, body)
    interface = _Interface(linktype, snaplen)
    for code, value in _options(data, order, pos, body + 8, end):
        if code == _OPT_IF_TSRESOL and len(value) >= 1:
            exponent = value[0] & 0x7F
            interface.ticks_per_second = 2**exponent if value[0] & 0x80 else 10**exponent
        elif code == _OPT_IF_TSOFFSET and len(value) == 8:
            (interface.offset_s,) = struct.unpack(order + "q", value)
    return interface


def _options(data: bytes, order: str, pos: int, start: int, end: int) -> list[tuple[int, bytes]]:
    """A block's options as (code, value) pairs, up to opt_endofopt or the block's end."""
    options: list[tuple[int, bytes]] = []
    header = struct.Struct(order + "HH")
    while end - start >= header.size:
        code, length = header.unpack_from(data, start)
        if code == _OPT_END:
            break
        value = start + header.size
        if length > end - value:
            raise _Damage(pos, f"pcapng option {code} runs past the end of its block")
        options.append((code, data[value : value + length]))
        start = value + ((length + 3) & ~3)
    return options


def _read_epb(
    data: bytes,
    order: str,
    pos: int,
    body: int,
    end: int,
    block_type: int,
    interfaces: list[_Interface],
    out: _Collector,
) -> None:
    """An Enhanced Packet Block, or the Obsolete Packet Block it replaced (16-bit if id)."""
    if end - body < 20:
        raise _Damage(pos, "pcapng packet block too short")
    if block_type == _BLOCK_EPB:
        iface, ts_high, ts_low, cap_len, _orig = struct.unpack_from(order + "IIIII", data, body)
    else:
        iface, _drops, ts_high, ts_low, cap_len, _orig = struct.unpack_from(
            order + "HHIIII", data, body
        )
    start = body + 20
    if cap_len > end - start:
        raise _Damage(pos, f"pcapng packet of {cap_len} bytes runs past the end of its block")
    if iface >= len(interfaces):
        out.skip(SKIP_UNKNOWN_INTERFACE)
        return
    interface = interfaces[iface]
    ts = interface.timestamp((ts_high << 32) | ts_low)
    out.packet(interface.linktype, data, start, start + cap_len, ts)


def _read_spb(
    data: bytes,
    order: str,
    pos: int,
    body: int,
    end: int,
    interfaces: list[_Interface],
    out: _Collector,
) -> None:
    """A Simple Packet Block: interface 0, no timestamp, captured length implied."""
    if end - body < 4:
        raise _Damage(pos, "pcapng simple packet block too short")
    (orig_len,) = struct.unpack_from(order + "I", data, body)
    if not interfaces:
        out.skip(SKIP_UNKNOWN_INTERFACE)
        return
    interface = interfaces[0]
    start = body + 4
    cap_len = min(orig_len, end - start)
    if interface.snaplen:
        cap_len = min(cap_len, interface.snaplen)
    out.packet(interface.linktype, data, start, start + cap_len, None)


# --- packet layers -------------------------------------------------------------------------


def _decode_link(linktype: int, buf: bytes, pos: int, end: int) -> _Decoded:
    """Strip the link-layer header of ``linktype`` and decode what it carries."""
    if linktype == LINKTYPE_ETHERNET:
        if end - pos < 14:
            return SKIP_TRUNCATED
        (ethertype,) = _U16.unpack_from(buf, pos + 12)
        return _decode_ethertype(ethertype, buf, pos + 14, end)
    if linktype in (LINKTYPE_RAW, LINKTYPE_RAW_12, LINKTYPE_RAW_14):
        if end - pos < 1:
            return SKIP_TRUNCATED
        version = buf[pos] >> 4
        if version == 4:
            return _decode_ipv4(buf, pos, end)
        return _decode_ipv6(buf, pos, end) if version == 6 else SKIP_NOT_IP
    if linktype == LINKTYPE_IPV4:
        return _decode_ipv4(buf, pos, end)
    if linktype == LINKTYPE_IPV6:
        return _decode_ipv6(buf, pos, end)
    if linktype == LINKTYPE_LINUX_SLL:
        if end - pos < 16:
            return SKIP_TRUNCATED
        (protocol,) = _U16.unpack_from(buf, pos + 14)
        return _decode_ethertype(protocol, buf, pos + 16, end)
    if linktype == LINKTYPE_LINUX_SLL2:
        if end - pos < 20:
            return SKIP_TRUNCATED
        (protocol,) = _U16.unpack_from(buf, pos)
        return _decode_ethertype(protocol, buf, pos + 20, end)
    if linktype in (LINKTYPE_NULL, LINKTYPE_LOOP):
        if end - pos < 4:
            return SKIP_TRUNCATED
        family = int.from_bytes(
            buf[pos : pos + 4], "big" if linktype == LINKTYPE_LOOP else "little"
        )
        if linktype == LINKTYPE_NULL and family and not family & 0xFFFF:
            family = int.from_bytes(family.to_bytes(4, "little"), "big")  # big-endian writer
        if family == _AF_INET:
            return _decode_ipv4(buf, pos + 4, end)
        return _decode_ipv6(buf, pos + 4, end) if family in _AF_INET6 else SKIP_NOT_IP
    return SKIP_UNSUPPORTED_LINKTYPE


def _decode_ethertype(ethertype: int, buf: bytes, pos: int, end: int) -> _Decoded:
    """Decode by EtherType, first stripping any 802.1Q / 802.1ad VLAN tags."""
    while ethertype in _VLAN_TPIDS:
        if end - pos < 4:
            return SKIP_TRUNCATED
        (ethertype,) = _U16.unpack_from(buf, pos + 2)
        pos += 4
    if ethertype == _ETHERTYPE_IPV4:
        return _decode_ipv4(buf, pos, end)
    if ethertype == _ETHERTYPE_IPV6:
        return _decode_ipv6(buf, pos, end)
    return SKIP_NOT_IP


def _decode_ipv4(buf: bytes, pos: int, end: int) -> _Decoded:
    """An IPv4 header: options by IHL, total length honoured (link padding dropped)."""
    if end - pos < 20:
        return SKIP_TRUNCATED
    version_ihl = buf[pos]
    header_len = (version_ihl & 0x0F) * 4
    (total_len,) = _U16.unpack_from(buf, pos + 2)
    if version_ihl >> 4 != 4 or header_len < 20 or total_len < header_len:
        return SKIP_BAD_IP
    if end - pos < header_len:
        return SKIP_TRUNCATED
    if buf[pos + 9] != _IPPROTO_UDP:
        return SKIP_NOT_UDP
    (flags_offset,) = _U16.unpack_from(buf, pos + 6)
    if flags_offset & 0x3FFF:  # more-fragments flag or a fragment offset
        return SKIP_FRAGMENT
    src = ".".join(map(str, buf[pos + 12 : pos + 16]))
    dst = ".".join(map(str, buf[pos + 16 : pos + 20]))
    declared_end = pos + total_len
    return _decode_udp(buf, pos + header_len, min(end, declared_end), declared_end, src, dst)


def _decode_ipv6(buf: bytes, pos: int, end: int) -> _Decoded:
    """An IPv6 header, walking hop-by-hop, routing, destination-options and AH headers."""
    if end - pos < 40:
        return SKIP_TRUNCATED
    if buf[pos] >> 4 != 6:
        return SKIP_BAD_IP
    (payload_len,) = _U16.unpack_from(buf, pos + 4)
    if payload_len == 0:  # a jumbogram, or a segmentation-offload artefact
        return SKIP_BAD_IP
    next_header = buf[pos + 6]
    src = str(ipaddress.IPv6Address(buf[pos + 8 : pos + 24]))
    dst = str(ipaddress.IPv6Address(buf[pos + 24 : pos + 40]))
    declared_end = pos + 40 + payload_len
    end = min(end, declared_end)
    pos += 40
    while next_header != _IPPROTO_UDP:
        if next_header == _IPV6_FRAGMENT:
            if end - pos < 8:
                return SKIP_TRUNCATED
            (offset_flags,) = _U16.unpack_from(buf, pos + 2)
            if offset_flags & 0xFFF9:  # offset or more-fragments: only atomic ones pass
                return SKIP_FRAGMENT
            next_header, pos = buf[pos], pos + 8
        elif next_header in _IPV6_SKIPPABLE or next_header == _IPV6_AH:
            if end - pos < 2:
                return SKIP_TRUNCATED
            units = buf[pos + 1]
            length = (units + 2) * 4 if next_header == _IPV6_AH else (units + 1) * 8
            next_header, pos = buf[pos], pos + length
        else:
            return SKIP_NOT_UDP
        if pos > declared_end:
            return SKIP_BAD_IP
    return _decode_udp(buf, pos, end, declared_end, src, dst)


def _decode_udp(buf: bytes, pos: int, end: int, declared_end: int, src: str, dst: str) -> _Decoded:
    """A UDP header and payload; ``end`` is where capture stops, ``declared_end`` where IP does."""
    if end - pos < 8:
        return SKIP_TRUNCATED
    src_port, dst_port, length = _UDP.unpack_from(buf, pos)
    if length < 8 or length > declared_end - pos:
        return SKIP_BAD_UDP
    if length > end - pos:
        return SKIP_TRUNCATED
    return src, src_port, dst, dst_port, buf[pos + 8 : pos + length]


# --- writer --------------------------------------------------------------------------------

_WRITE_LINKTYPES = frozenset({LINKTYPE_ETHERNET, LINKTYPE_RAW, LINKTYPE_IPV4})
_PCAP_HEADER = struct.Struct("<IHHiIII")
_PCAP_RECORD = struct.Struct("<IIII")
_IPV4_HEADER = struct.Struct(">BBHHHBBH4s4s")
_TTL = 1  # the multicast default: the frames never leave a file, but they look sent


def write_pcap(
    packets: Iterable[tuple[float, bytes]],
    *,
    src: tuple[str, int] = ("127.0.0.1", 3000),
    dst: tuple[str, int] = ("239.255.0.1", 3000),
    linktype: int = LINKTYPE_ETHERNET,
) -> bytes:
    """A classic pcap (little-endian, microseconds) of UDP datagrams, one per payload.

    Each payload becomes an Ethernet (or raw IPv4) / IPv4 / UDP frame from ``src`` to
    ``dst`` with correct checksums.  The snap length is 65535 unless a frame is longer
    (a maximal datagram on Ethernet), so no frame is ever marked truncated.
    Raises ValueError for a payload above 65507 bytes, a timestamp that is not a finite
    time in the 32-bit pcap range, a bad address or port, or an unsupported link type.
    """
    if linktype not in _WRITE_LINKTYPES:
        raise ValueError(f"cannot write link type {linktype}; use Ethernet (1), 101 or 228")
    src_ip, src_port = _ipv4_endpoint(src, "src")
    dst_ip, dst_port = _ipv4_endpoint(dst, "dst")
    link = b""
    if linktype == LINKTYPE_ETHERNET:
        link = _dst_mac(dst_ip) + b"\x02\x00" + src_ip + _U16.pack(_ETHERTYPE_IPV4)
    chunks: list[bytes] = []
    snaplen = 65535
    for index, (ts, payload) in enumerate(packets):
        payload = bytes(payload)
        if len(payload) > MAX_UDP_PAYLOAD:
            raise ValueError(
                f"payload {index} of {len(payload)} bytes does not fit one IPv4 datagram "
                f"(at most {MAX_UDP_PAYLOAD})"
            )
        sec, usec = _split_timestamp(ts)
        frame = link + _ipv4_udp(src_ip, src_port, dst_ip, dst_port, payload, index & 0xFFFF)
        chunks.append(_PCAP_RECORD.pack(sec, usec, len(frame), len(frame)))
        chunks.append(frame)
        snaplen = max(snaplen, len(frame))
    header = _PCAP_HEADER.pack(0xA1B2C3D4, 2, 4, 0, 0, snaplen, linktype)
    return header + b"".join(chunks)


def _ipv4_endpoint(endpoint: tuple[str, int], name: str) -> tuple[bytes, int]:
    """Packed IPv4 address and validated port of an (address, port) pair."""
    address, port = endpoint
    try:
        packed = ipaddress.IPv4Address(address).packed
    except ValueError as exc:
        raise ValueError(f"{name} address {address!r} is not an IPv4 address") from exc
    if not 0 <= port <= 0xFFFF:
        raise ValueError(f"{name} port {port} outside 0..65535")
    return packed, port


def _dst_mac(ip: bytes) -> bytes:
    """RFC 1112 group MAC for multicast, broadcast for 255.255.255.255, else a local MAC."""
    if 224 <= ip[0] <= 239:
        return b"\x01\x00\x5e" + bytes([ip[1] & 0x7F]) + ip[2:]
    if ip == b"\xff\xff\xff\xff":
        return b"\xff" * 6
    return b"\x02\x00" + ip


def _split_timestamp(ts: float) -> tuple[int, int]:
    """Whole seconds and microseconds of a timestamp, rounded to the nearest microsecond."""
    if not math.isfinite(ts) or ts < 0:
        raise ValueError(f"timestamp {ts!r} is not a finite time since the epoch")
    sec = math.floor(ts)
    usec = round((ts - sec) * 1_000_000)
    if usec >= 1_000_000:
        sec, usec = sec + 1, usec - 1_000_000
    if sec > 0xFFFFFFFF:
        raise ValueError(f"timestamp {ts!r} beyond the 32-bit seconds of classic pcap")
    return sec, usec


def _ipv4_udp(
    src_ip: bytes, src_port: int, dst_ip: bytes, dst_port: int, payload: bytes, ident: int
) -> bytes:
    """An IPv4 header (don't-fragment, TTL 1) and a UDP datagram, both checksummed."""
    udp_len = 8 + len(payload)
    pseudo = src_ip + dst_ip + struct.pack(">BBH", 0, _IPPROTO_UDP, udp_len)
    udp_header = _UDP.pack(src_port, dst_port, udp_len)
    checksum = internet_checksum(pseudo + udp_header + b"\0\0" + payload) or 0xFFFF
    udp = udp_header + _U16.pack(checksum) + payload
    fields = [0x45, 0, 20 + udp_len, ident, 0x4000, _TTL, _IPPROTO_UDP, 0, src_ip, dst_ip]
    fields[7] = internet_checksum(_IPV4_HEADER.pack(*fields))
    return _IPV4_HEADER.pack(*fields) + udp


def internet_checksum(data: bytes) -> int:
    """The RFC 1071 ones'-complement checksum of ``data`` (odd lengths padded with zero)."""
    if len(data) % 2:
        data += b"\0"
    total = sum(struct.unpack(f">{len(data) // 2}H", data))
    while total > 0xFFFF:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF
