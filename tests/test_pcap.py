"""Tests of the sans-I/O pcap/pcapng reader and the pcap writer.

Captures are handcrafted here with struct (not with the writer) so the reader is checked
against the file formats, not against itself.
"""

from __future__ import annotations

import random
import shutil
import struct
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dve.protocol.errors import CaptureError
from dve.protocol.pcap import (
    LINKTYPE_ETHERNET,
    LINKTYPE_IPV4,
    LINKTYPE_IPV6,
    LINKTYPE_LINUX_SLL,
    LINKTYPE_LINUX_SLL2,
    LINKTYPE_LOOP,
    LINKTYPE_NULL,
    LINKTYPE_RAW,
    MAX_UDP_PAYLOAD,
    CaptureReadResult,
    UdpRecord,
    is_capture,
    read_udp_payloads,
    write_pcap,
)

PAYLOAD = b"\x07\x01\x01\x01" + bytes(range(40))
V6_SRC = bytes.fromhex("fe800000000000000000000000000001")
V6_DST = bytes.fromhex("ff020000000000000000000000000101")


# --- independent builders --------------------------------------------------------------------


def udp(payload: bytes, sport: int = 3000, dport: int = 3001) -> bytes:
    """A UDP datagram with a zero (unset) checksum."""
    return struct.pack(">HHHH", sport, dport, 8 + len(payload), 0) + payload


def ipv4(
    body: bytes,
    *,
    proto: int = 17,
    src: bytes = bytes([10, 0, 0, 1]),
    dst: bytes = bytes([239, 1, 2, 3]),
    flags_offset: int = 0,
    options: bytes = b"",
) -> bytes:
    """An IPv4 packet (checksum left zero: the reader must not care)."""
    ihl = 5 + len(options) // 4
    header = struct.pack(
        ">BBHHHBBH4s4s", 0x40 | ihl, 0, ihl * 4 + len(body), 1, flags_offset, 64, proto, 0, src, dst
    )
    return header + options + body


def ipv6(body: bytes, next_header: int = 17) -> bytes:
    """An IPv6 packet from fe80::1 to ff02::101."""
    return struct.pack(">IHBB", 6 << 28, len(body), next_header, 1) + V6_SRC + V6_DST + body


def ether(packet: bytes, ethertype: int = 0x0800, tags: tuple[int, ...] = ()) -> bytes:
    """An Ethernet II frame, with optional VLAN TPIDs stacked outermost first."""
    frame = b"\x01\x00\x5e\x01\x02\x03" + b"\x02\x00\x0a\x00\x00\x01"
    for index, tpid in enumerate(tags):
        frame += struct.pack(">H", tpid) + struct.pack(">H", 100 + index)
    return frame + struct.pack(">H", ethertype) + packet


def pcap(
    frames: list[tuple[int, int, bytes]],
    linktype: int = LINKTYPE_ETHERNET,
    order: str = "<",
    nano: bool = False,
) -> bytes:
    """A classic pcap of (seconds, fraction, frame) records."""
    magic = 0xA1B23C4D if nano else 0xA1B2C3D4
    out = struct.pack(order + "IHHiIII", magic, 2, 4, 0, 0, 65535, linktype)
    for sec, frac, frame in frames:
        out += struct.pack(order + "IIII", sec, frac, len(frame), len(frame)) + frame
    return out


def pad4(data: bytes) -> bytes:
    """Pad to a multiple of four bytes, as pcapng requires."""
    return data + b"\0" * (-len(data) % 4)


def block(order: str, block_type: int, body: bytes) -> bytes:
    """A pcapng block: type, total length, body, total length."""
    body = pad4(body)
    length = 12 + len(body)
    return struct.pack(order + "II", block_type, length) + body + struct.pack(order + "I", length)


def shb(order: str) -> bytes:
    """A Section Header Block with an unknown section length."""
    return block(order, 0x0A0D0D0A, struct.pack(order + "IHHq", 0x1A2B3C4D, 1, 0, -1))


def option(order: str, code: int, value: bytes) -> bytes:
    """One pcapng option, padded."""
    return struct.pack(order + "HH", code, len(value)) + pad4(value)


def idb(order: str, linktype: int, options: bytes = b"", snaplen: int = 0) -> bytes:
    """An Interface Description Block."""
    if options:
        options += struct.pack(order + "HH", 0, 0)
    return block(order, 1, struct.pack(order + "HHI", linktype, 0, snaplen) + options)


def epb(order: str, iface: int, ticks: int, frame: bytes) -> bytes:
    """An Enhanced Packet Block."""
    head = struct.pack(
        order + "IIIII", iface, ticks >> 32, ticks & 0xFFFFFFFF, len(frame), len(frame)
    )
    return block(order, 6, head + frame)


def spb(order: str, frame: bytes) -> bytes:
    """A Simple Packet Block."""
    return block(order, 3, struct.pack(order + "I", len(frame)) + frame)


def one(result: CaptureReadResult) -> UdpRecord:
    """The single record of a result that must hold exactly one, with nothing skipped."""
    assert result.error is None
    assert result.skipped == {}
    assert len(result.records) == 1
    return result.records[0]


# --- writer / reader round trip --------------------------------------------------------------


def test_round_trip_addresses_ports_timestamps() -> None:
    packets = [(1_700_000_000.123456, b"a"), (1_700_000_001.5, PAYLOAD), (0.000001, b"")]
    data = write_pcap(packets, src=("10.1.2.3", 4000), dst=("239.255.0.1", 3000))
    assert is_capture(data)
    result = read_udp_payloads(data)
    assert result.format == "pcap"
    assert result.error is None and result.skipped == {} and result.packets == 3
    assert result.payloads == [p for _, p in packets]
    for (ts, _), record, frame in zip(packets, result.records, (1, 2, 3), strict=True):
        assert record.timestamp == pytest.approx(ts, abs=1e-6)
        assert (record.src, record.src_port) == ("10.1.2.3", 4000)
        assert (record.dst, record.dst_port) == ("239.255.0.1", 3000)
        assert record.frame == frame


def test_written_header_and_frame_layout() -> None:
    data = write_pcap([(1.0, b"xy")], dst=("239.129.2.3", 3000))
    magic, major, minor, _, _, snaplen, linktype = struct.unpack_from("<IHHiIII", data)
    assert (magic, major, minor, snaplen, linktype) == (0xA1B2C3D4, 2, 4, 65535, 1)
    frame = data[40:]
    assert frame[:6] == bytes.fromhex("01005e010203")  # low 23 bits of 239.129.2.3
    assert frame[6] & 0x03 == 0x02  # locally administered unicast source
    assert frame[12:14] == b"\x08\x00"
    assert frame[14 + 8] == 1  # TTL
    unicast = write_pcap([(1.0, b"")], dst=("192.168.1.9", 3000))
    assert unicast[40:46] == bytes.fromhex("0200c0a80109")


def fold(total: int) -> int:
    """Fold a wide sum into 16 bits, ones'-complement style."""
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return total


def np_sum16(data: bytes) -> int:
    """Ones'-complement sum of big-endian 16-bit words, computed with numpy."""
    padded = data + b"\0" * (len(data) % 2)
    return fold(int(np.frombuffer(padded, dtype=">u2").astype(np.uint64).sum()))


@pytest.mark.parametrize("size", [0, 1, 2, 37, 1400, MAX_UDP_PAYLOAD])
def test_checksums_verify_independently(size: int) -> None:
    payload = random.Random(size).randbytes(size)
    data = write_pcap([(5.0, payload)], src=("192.0.2.7", 12345), dst=("239.255.0.1", 3000))
    frame = data[40:]
    ip = frame[14:34]
    # Receiver's rule: the sum over a header that includes its checksum is 0xFFFF.
    assert np_sum16(ip) == 0xFFFF
    (stored,) = struct.unpack(">H", ip[10:12])
    assert stored == (~np_sum16(ip[:10] + b"\0\0" + ip[12:]) & 0xFFFF)
    datagram = frame[34:]
    assert len(datagram) == 8 + size
    pseudo = ip[12:20] + struct.pack(">BBH", 0, 17, len(datagram))
    assert np_sum16(pseudo + datagram) == 0xFFFF
    (udp_sum,) = struct.unpack(">H", datagram[6:8])
    assert udp_sum != 0  # zero would mean "no checksum"


def test_maximal_datagram_raises_snaplen() -> None:
    data = write_pcap([(1.0, bytes(MAX_UDP_PAYLOAD))])
    (snaplen,) = struct.unpack_from("<I", data, 16)
    assert snaplen == 14 + 20 + 8 + MAX_UDP_PAYLOAD
    assert read_udp_payloads(data).payloads == [bytes(MAX_UDP_PAYLOAD)]


@pytest.mark.parametrize("linktype", [LINKTYPE_RAW, LINKTYPE_IPV4])
def test_write_raw_ip(linktype: int) -> None:
    data = write_pcap([(2.0, b"raw")], linktype=linktype)
    assert struct.unpack_from("<I", data, 20)[0] == linktype
    assert one(read_udp_payloads(data)).payload == b"raw"


@pytest.mark.parametrize(
    ("packets", "kwargs"),
    [
        ([(1.0, bytes(MAX_UDP_PAYLOAD + 1))], {}),
        ([(float("nan"), b"")], {}),
        ([(-1.0, b"")], {}),
        ([(2.0**33, b"")], {}),
        ([(1.0, b"")], {"dst": ("ff02::1", 3000)}),
        ([(1.0, b"")], {"src": ("127.0.0.1", 70000)}),
        ([(1.0, b"")], {"linktype": LINKTYPE_LINUX_SLL}),
    ],
)
def test_writer_rejects(packets: list[tuple[float, bytes]], kwargs: dict[str, object]) -> None:
    with pytest.raises(ValueError):
        write_pcap(packets, **kwargs)  # type: ignore[arg-type]


@settings(max_examples=100, deadline=None)
@given(
    st.lists(
        st.tuples(
            st.integers(min_value=0, max_value=2**32 - 1),
            st.integers(min_value=0, max_value=999_999),
            st.binary(max_size=600),
        ),
        max_size=20,
    ),
    st.integers(min_value=0, max_value=65535),
    st.integers(min_value=0, max_value=65535),
)
def test_round_trip_property(items: list[tuple[int, int, bytes]], sport: int, dport: int) -> None:
    packets = [(sec + usec / 1e6, payload) for sec, usec, payload in items]
    data = write_pcap(packets, src=("10.0.0.2", sport), dst=("10.0.0.3", dport))
    result = read_udp_payloads(data)
    assert result.error is None and result.skipped == {}
    assert result.payloads == [payload for _, _, payload in items]
    for (sec, usec, _), record in zip(items, result.records, strict=True):
        assert record.timestamp is not None
        assert round(record.timestamp * 1e6) == sec * 1_000_000 + usec
        assert (record.src_port, record.dst_port) == (sport, dport)


# --- classic pcap variants -------------------------------------------------------------------


@pytest.mark.parametrize("order", ["<", ">"])
@pytest.mark.parametrize("nano", [False, True])
def test_classic_byte_orders_and_resolutions(order: str, nano: bool) -> None:
    frac = 123_456_789 if nano else 123_456
    data = pcap([(1_600_000_000, frac, ether(ipv4(udp(PAYLOAD))))], order=order, nano=nano)
    assert is_capture(data)
    record = one(read_udp_payloads(data))
    assert record.timestamp == pytest.approx(1_600_000_000.123456789 if nano else 1.6e9 + 0.123456)
    assert (record.src, record.src_port, record.dst, record.dst_port) == (
        "10.0.0.1",
        3000,
        "239.1.2.3",
        3001,
    )
    assert record.payload == PAYLOAD


def test_ethernet_padding_and_ip_options_are_honoured() -> None:
    short = ipv4(udp(b"hi"), options=b"\x01\x01\x01\x00")  # NOP NOP NOP EOL
    frame = ether(short) + b"\xee" * 20  # padded to the Ethernet minimum and beyond
    assert one(read_udp_payloads(pcap([(1, 0, frame)]))).payload == b"hi"


@pytest.mark.parametrize("tags", [(0x8100,), (0x88A8, 0x8100), (0x9100, 0x8100)])
def test_vlan_tags(tags: tuple[int, ...]) -> None:
    frame = ether(ipv4(udp(PAYLOAD)), tags=tags)
    assert one(read_udp_payloads(pcap([(1, 0, frame)]))).payload == PAYLOAD


def sll(packet: bytes, protocol: int = 0x0800) -> bytes:
    """A Linux cooked (v1) header: type, ARPHRD, address length, address, protocol."""
    return struct.pack(">HHH8sH", 0, 1, 6, b"\x02\x00\x00\x00\x00\x01", protocol) + packet


def sll2(packet: bytes, protocol: int = 0x0800) -> bytes:
    """A Linux cooked v2 header: protocol, reserved, ifindex, ARPHRD, type, addr len, addr."""
    return struct.pack(">HHIHBB8s", protocol, 0, 2, 1, 0, 6, b"\x02" + bytes(7)) + packet


@pytest.mark.parametrize(
    ("linktype", "frame"),
    [
        (LINKTYPE_LINUX_SLL, sll(ipv4(udp(PAYLOAD)))),
        (LINKTYPE_LINUX_SLL, sll(ipv6(udp(PAYLOAD)), 0x86DD)),
        (LINKTYPE_LINUX_SLL2, sll2(ipv4(udp(PAYLOAD)))),
        (LINKTYPE_LINUX_SLL2, sll2(ipv6(udp(PAYLOAD)), 0x86DD)),
        (LINKTYPE_RAW, ipv4(udp(PAYLOAD))),
        (LINKTYPE_RAW, ipv6(udp(PAYLOAD))),
        (12, ipv4(udp(PAYLOAD))),
        (14, ipv6(udp(PAYLOAD))),
        (LINKTYPE_IPV4, ipv4(udp(PAYLOAD))),
        (LINKTYPE_IPV6, ipv6(udp(PAYLOAD))),
        (LINKTYPE_NULL, struct.pack("<I", 2) + ipv4(udp(PAYLOAD))),
        (LINKTYPE_NULL, struct.pack(">I", 2) + ipv4(udp(PAYLOAD))),
        (LINKTYPE_NULL, struct.pack("<I", 30) + ipv6(udp(PAYLOAD))),
        (LINKTYPE_NULL, struct.pack(">I", 24) + ipv6(udp(PAYLOAD))),
        (LINKTYPE_LOOP, struct.pack(">I", 2) + ipv4(udp(PAYLOAD))),
    ],
)
def test_link_types(linktype: int, frame: bytes) -> None:
    record = one(read_udp_payloads(pcap([(7, 0, frame)], linktype=linktype)))
    assert record.payload == PAYLOAD
    assert (record.src_port, record.dst_port) == (3000, 3001)
    assert record.src in ("10.0.0.1", "fe80::1")


def test_ipv6_extension_headers() -> None:
    hop = bytes([60, 0]) + bytes(6)  # hop-by-hop → destination options, 8 bytes
    dest = bytes([43, 1]) + bytes(14)  # destination options → routing, 16 bytes
    routing = bytes([44, 0]) + bytes(6)  # routing → fragment
    atomic = bytes([17, 0, 0, 0]) + b"\0\0\0\x01"  # offset 0, no more fragments
    record = one(
        read_udp_payloads(
            pcap([(1, 0, ether(ipv6(hop + dest + routing + atomic + udp(PAYLOAD), 0), 0x86DD))])
        )
    )
    assert (record.src, record.dst, record.payload) == ("fe80::1", "ff02::101", PAYLOAD)


def test_skips_are_counted_by_reason() -> None:
    tcp = struct.pack(">HHIIHHHH", 1, 2, 0, 0, 0x5002, 0, 0, 0)
    frames = [
        ether(ipv4(udp(b"good"))),
        ether(ipv4(tcp, proto=6)),  # TCP
        ether(ipv4(b"\x08\0\0\0\0\0\0\0", proto=1)),  # ICMP echo
        ether(ipv6(b"\x80\0\0\0\0\0\0\0", next_header=58), 0x86DD),  # ICMPv6
        ether(b"\0" * 28, ethertype=0x0806),  # ARP
        ether(ipv4(udp(b"first part"), flags_offset=0x2000)),  # first fragment (MF)
        ether(ipv4(b"tail", flags_offset=0x0010)),  # later fragment
        ether(ipv6(bytes([17, 0, 0, 0x11]) + b"\0\0\0\1" + b"x", 44), 0x86DD),  # v6 fragment
        ether(ipv4(udp(PAYLOAD)))[:-5],  # cut by the snap length
        ether(ipv4(udp(PAYLOAD)))[:20],  # cut inside the IP header
        ether(ipv4(struct.pack(">HHHH", 1, 2, 4, 0))),  # UDP length below 8
        ether(b"\x50" + bytes(30)),  # IPv4 EtherType, version 5
        ether(ipv4(udp(b"good too"))),
    ]
    result = read_udp_payloads(pcap([(i, 0, f) for i, f in enumerate(frames)]))
    assert result.payloads == [b"good", b"good too"]
    assert [r.frame for r in result.records] == [1, 13]
    assert result.packets == 13
    assert result.skipped == {
        "not_udp": 3,
        "not_ip": 1,
        "fragment": 3,
        "truncated": 2,
        "bad_udp": 1,
        "bad_ip": 1,
    }


@pytest.mark.parametrize(
    ("linktype", "size"),
    [
        (LINKTYPE_ETHERNET, 13),
        (LINKTYPE_ETHERNET, 17),  # inside a VLAN tag
        (LINKTYPE_LINUX_SLL, 15),
        (LINKTYPE_LINUX_SLL2, 19),
        (LINKTYPE_NULL, 3),
        (LINKTYPE_RAW, 0),
        (LINKTYPE_IPV4, 19),
        (LINKTYPE_IPV6, 39),
    ],
)
def test_short_link_frames_are_truncated(linktype: int, size: int) -> None:
    frame = ether(ipv4(udp(b"")), tags=(0x8100,)) if linktype == LINKTYPE_ETHERNET else bytes(64)
    result = read_udp_payloads(pcap([(1, 0, frame[:size])], linktype=linktype))
    assert result.skipped == {"truncated": 1}


def test_short_headers_inside_ip_are_truncated() -> None:
    frames = [
        ether(ipv4(udp(b""), options=bytes(8)))[: 14 + 24],  # inside IPv4 options
        ether(ipv6(bytes([60, 0]) + bytes(6) + udp(b""), 0), 0x86DD)[: 14 + 41],  # ext header
        ether(ipv6(bytes([17, 0, 0, 0]) + bytes(4) + udp(b""), 44), 0x86DD)[: 14 + 44],  # frag
        ether(ipv6(udp(b"abc")), 0x86DD)[: 14 + 45],  # UDP header
    ]
    result = read_udp_payloads(pcap([(1, 0, f) for f in frames]))
    assert result.skipped == {"truncated": 4}


def test_ipv6_oddities_are_bad_ip() -> None:
    jumbo = ipv6(udp(b"j"))
    jumbo = jumbo[:4] + b"\0\0" + jumbo[6:]
    overlong = ipv6(bytes([17, 200]) + bytes(6) + udp(b""), 60)  # ext header beyond payload
    frames = [ether(jumbo, 0x86DD), ether(overlong, 0x86DD), ether(b"\x40" + bytes(60), 0x86DD)]
    result = read_udp_payloads(pcap([(1, 0, f) for f in frames]))
    assert result.skipped == {"bad_ip": 3}


def test_writer_broadcast_mac_and_microsecond_carry() -> None:
    data = write_pcap([(1.9999999, b"")], dst=("255.255.255.255", 3000))
    assert data[40:46] == b"\xff" * 6
    assert struct.unpack_from("<II", data, 24) == (2, 0)


def test_unsupported_linktype_is_skipped() -> None:
    result = read_udp_payloads(pcap([(1, 0, b"\0" * 40)], linktype=127))
    assert result.records == [] and result.skipped == {"unsupported_linktype": 1}


# --- pcapng ----------------------------------------------------------------------------------


@pytest.mark.parametrize("order", ["<", ">"])
def test_pcapng_shb_idb_epb_spb(order: str) -> None:
    tsresol = option(order, 9, b"\x09")  # nanoseconds
    frame = ether(ipv4(udp(PAYLOAD)))
    ticks = 1_650_000_000 * 10**9 + 987_654_321
    data = (
        shb(order)
        + idb(order, LINKTYPE_ETHERNET, tsresol + option(order, 2, b"eth0"))
        + block(order, 4, b"\0\0\0\0")  # a Name Resolution Block, skipped
        + epb(order, 0, ticks, frame)
        + block(order, 0x00000BAD, b"custom")  # a custom block, skipped
        + spb(order, frame)
        + block(order, 5, bytes(12))  # an Interface Statistics Block, skipped
    )
    assert is_capture(data)
    result = read_udp_payloads(data)
    assert result.format == "pcapng" and result.error is None and result.skipped == {}
    assert result.payloads == [PAYLOAD, PAYLOAD]
    assert result.records[0].timestamp == pytest.approx(1_650_000_000.987654321, abs=1e-6)
    assert result.records[1].timestamp is None
    assert result.records[1].frame == 2


def test_pcapng_default_resolution_offset_binary_resolution_and_sections() -> None:
    frame = ipv4(udp(b"s"))
    data = (
        shb("<")
        + idb("<", LINKTYPE_RAW)  # microseconds by default
        + idb("<", LINKTYPE_RAW, option("<", 9, b"\x86") + option("<", 14, struct.pack("<q", 100)))
        + epb("<", 0, 1_000_000 * 5 + 250_000, frame)
        + epb("<", 1, 64 * 3 + 16, frame)  # 2^-6 s ticks, offset 100 s
        + epb("<", 2, 0, frame)  # no such interface
        + shb(">")  # a new section in the other byte order: interfaces reset
        + epb(">", 0, 0, frame)
        + idb(">", LINKTYPE_IPV4)
        + epb(">", 0, 7_000_000, frame)
    )
    result = read_udp_payloads(data)
    assert [r.timestamp for r in result.records] == [5.25, 103.25, 7.0]
    assert result.skipped == {"unknown_interface": 2}
    assert result.packets == 5


def test_pcapng_obsolete_packet_block_and_spb_snaplen() -> None:
    frame = ether(ipv4(udp(b"old")))
    opb = block("<", 2, struct.pack("<HHIIII", 0, 0, 0, 2_000_000, len(frame), len(frame)) + frame)
    cut = ether(ipv4(udp(PAYLOAD)))
    data = shb("<") + idb("<", LINKTYPE_ETHERNET, snaplen=30) + opb + spb("<", cut)
    result = read_udp_payloads(data)
    assert result.payloads == [b"old"]  # OPB ignores snaplen; the SPB is cut to 30 bytes
    assert result.records[0].timestamp == 2.0
    assert result.skipped == {"truncated": 1}


# --- damage ----------------------------------------------------------------------------------


def good_pcap() -> bytes:
    """Three good packets in a classic pcap."""
    return pcap([(i, 0, ether(ipv4(udp(bytes([i]) * 10)))) for i in range(3)])


def good_pcapng() -> bytes:
    """A two-section pcapng with several block types."""
    frame = ether(ipv4(udp(PAYLOAD)), tags=(0x8100,))
    return (
        shb("<")
        + idb("<", LINKTYPE_ETHERNET, option("<", 9, b"\x09"))
        + epb("<", 0, 10**18, frame)
        + spb("<", frame)
        + shb(">")
        + idb(">", LINKTYPE_LINUX_SLL2)
        + epb(">", 0, 5, sll2(ipv6(udp(b"v6")), 0x86DD))
        + block(">", 5, bytes(12))
    )


@pytest.mark.parametrize(
    ("data", "where"),
    [
        (b"", "offset 0"),
        (b"GIF89a" + bytes(40), "offset 0"),
        (b"\xd4\xc3\xb2\xa1\x02\x00", "offset 0"),
        (good_pcap()[:24] + b"\0" * 7, "offset 24"),
        (good_pcap()[:24] + struct.pack("<IIII", 0, 0, 10**6, 10**6), "offset 24"),
        (good_pcap()[:24] + struct.pack("<IIII", 0, 0, 100, 100) + bytes(50), "offset 24"),
        (good_pcapng()[:10], "offset 0"),
        (good_pcapng()[:40], "offset 28"),
        (b"\x0a\x0d\x0d\x0a" + struct.pack("<I", 28) + b"\x11\x22\x33\x44" + bytes(16), "offset 8"),
        (shb("<")[:-4] + struct.pack("<I", 32), "offset 0"),
        (shb("<") + struct.pack("<II", 1, 14) + bytes(6), "offset 28"),
        (shb("<") + struct.pack("<II", 6, 16) + bytes(8), "offset 28"),  # trailer 0
        (block("<", 0x0A0D0D0A, struct.pack("<I", 0x1A2B3C4D)), "offset 0"),  # SHB too short
        (
            shb("<") + block("<", 0x0A0D0D0A, struct.pack("<IHHq", 0x1A2B3C4D, 2, 0, -1)),
            "offset 28",
        ),
        (shb("<") + block("<", 1, bytes(4)), "offset 28"),  # IDB too short
        (shb("<") + block("<", 6, bytes(16)), "offset 28"),  # EPB too short
        (shb("<") + block("<", 2, bytes(16)), "offset 28"),  # OPB too short
        (shb("<") + block("<", 3, b""), "offset 28"),  # SPB too short
        (shb("<") + idb("<", 1) + epb("<", 0, 0, b"x")[:-4] + b"\0\0\0\0", "offset 48"),
        (shb("<") + block("<", 1, struct.pack("<HHIHH", 1, 0, 0, 9, 8)), "offset 28"),
        (good_pcap()[:4] + struct.pack("<HH", 3, 0) + good_pcap()[8:24], "offset 4"),
    ],
)
def test_damage_before_any_packet_raises(data: bytes, where: str) -> None:
    with pytest.raises(CaptureError, match=rf"byte {where}\b"):
        read_udp_payloads(data)


def test_damage_after_packets_keeps_them() -> None:
    data = good_pcap()
    cut = data[:-5]
    result = read_udp_payloads(cut)
    assert result.payloads == [bytes([0]) * 10, bytes([1]) * 10]
    assert result.error is not None and "runs past the end" in result.error
    record_len = 16 + len(ether(ipv4(udp(bytes(10)))))
    assert result.error_offset == 24 + 2 * record_len
    assert f"offset {result.error_offset}" in result.error
    with pytest.raises(CaptureError, match="runs past the end"):
        read_udp_payloads(cut, strict=True)
    # a partial record header at the end, as a killed tcpdump leaves it
    tail = read_udp_payloads(data + b"\0" * 9)
    assert len(tail.records) == 3 and tail.error is not None and "truncated" in tail.error


def test_pcapng_damage_after_packets_keeps_them() -> None:
    data = good_pcapng()
    bad_trailer = data[:-4] + b"\xff\xff\xff\xff"
    result = read_udp_payloads(bad_trailer)
    assert len(result.records) == 3
    assert result.error is not None and "trailer" in result.error
    with pytest.raises(CaptureError):
        read_udp_payloads(bad_trailer, strict=True)


def test_is_capture() -> None:
    assert is_capture(good_pcap()) and is_capture(good_pcapng())
    assert is_capture(pcap([], order=">", nano=True))
    assert not is_capture(b"") and not is_capture(b"\x07\x01\x01\x01" + bytes(20))
    assert not is_capture(b"\x0a\x0d\x0d\x0a" + bytes(20))  # no byte-order magic


# --- fuzz ------------------------------------------------------------------------------------


def check_result(result: CaptureReadResult) -> None:
    """Invariants every successful read must keep, damaged input or not."""
    assert result.packets == len(result.records) + sum(result.skipped.values())
    for record in result.records:
        assert isinstance(record.payload, bytes)
        assert 0 <= record.src_port <= 0xFFFF and 0 <= record.dst_port <= 0xFFFF
        assert record.timestamp is None or isinstance(record.timestamp, float)


def mutate(rng: random.Random, data: bytes) -> bytes:
    """One random damage: a truncation, bit flips, a random span, an insertion or a cut."""
    buf = bytearray(data)
    kind = rng.randrange(5)
    if kind == 0:
        return bytes(buf[: rng.randrange(len(buf) + 1)])
    if kind == 1:
        for _ in range(rng.randint(1, 8)):
            buf[rng.randrange(len(buf))] ^= 1 << rng.randrange(8)
    elif kind == 2:
        start = rng.randrange(len(buf))
        span = rng.randint(1, 16)
        buf[start : start + span] = rng.randbytes(span)
    elif kind == 3:
        at = rng.randrange(len(buf) + 1)
        buf[at:at] = rng.randbytes(rng.randint(1, 12))
    else:
        start = rng.randrange(len(buf))
        del buf[start : start + rng.randint(1, 12)]
    return bytes(buf)


def fuzz_seeds() -> list[bytes]:
    """Valid captures that between them reach every reader path."""
    v6 = ipv6(bytes([60, 0]) + bytes(6) + udp(b"six"), 0)
    return [
        good_pcap(),
        good_pcapng(),
        write_pcap([(1.5, PAYLOAD), (2.5, b"")]),
        pcap([(1, 2, sll(v6, 0x86DD))], LINKTYPE_LINUX_SLL, order=">", nano=True),
        pcap([(1, 2, struct.pack("<I", 2) + ipv4(udp(b"n")))], LINKTYPE_NULL),
        shb(">") + idb(">", LINKTYPE_RAW, option(">", 9, b"\x83")) + spb(">", v6),
    ]


def test_seeded_mutation_fuzz_raises_only_capture_error() -> None:
    rng = random.Random(0xD15)
    seeds = fuzz_seeds()
    outcomes = {"ok": 0, "damaged": 0, "raised": 0}
    for _ in range(5000):
        data = mutate(rng, rng.choice(seeds))
        if rng.random() < 0.3:
            data = mutate(rng, data)
        try:
            result = read_udp_payloads(data, strict=rng.random() < 0.2)
        except CaptureError:
            outcomes["raised"] += 1
            continue
        check_result(result)
        outcomes["damaged" if result.error else "ok"] += 1
    assert all(outcomes.values()), outcomes  # every branch of the policy was exercised


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from([b"\xd4\xc3\xb2\xa1", b"\xa1\xb2\x3c\x4d", b"\x0a\x0d\x0d\x0a", b""]),
    st.binary(max_size=300),
)
def test_arbitrary_bytes_raise_only_capture_error(magic: bytes, tail: bytes) -> None:
    try:
        result = read_udp_payloads(magic + tail)
    except CaptureError:
        return
    check_result(result)


# --- external tools --------------------------------------------------------------------------


@pytest.mark.skipif(shutil.which("tshark") is None, reason="tshark is not installed")
def test_tshark_reads_written_pcap(tmp_path: Path) -> None:
    path = tmp_path / "dis.pcap"
    path.write_bytes(write_pcap([(1.0, PAYLOAD), (2.0, b"\x01\x02")]))
    fields = "-T fields -e udp.dstport -e data.data -e ip.checksum.status -e udp.checksum.status"
    prefs = "-o ip.check_checksum:TRUE -o udp.check_checksum:TRUE -d udp.port==3000,data"
    command = ["tshark", "-r", str(path), *fields.split(), *prefs.split()]
    out = subprocess.run(command, check=True, capture_output=True, text=True, timeout=60).stdout
    rows = [line.split("\t") for line in out.splitlines() if line]
    assert [row[1].replace(":", "") for row in rows] == [PAYLOAD.hex(), "0102"]
    # Checksum status 1 is "Good" (0 bad, 2 unverified).
    assert all(row[2] in ("1", "Good") and row[3] in ("1", "Good") for row in rows), rows


@pytest.mark.skipif(shutil.which("tcpdump") is None, reason="tcpdump is not installed")
def test_tcpdump_reads_written_pcap(tmp_path: Path) -> None:
    path = tmp_path / "dis.pcap"
    path.write_bytes(write_pcap([(1.0, PAYLOAD)], src=("10.0.0.9", 3000)))
    out = subprocess.run(
        ["tcpdump", "-nn", "-vv", "-r", str(path)],
        check=True,
        capture_output=True,
        text=True,
        timeout=60,
    ).stdout
    assert "10.0.0.9.3000 > 239.255.0.1.3000" in out
    assert "bad" not in out.lower()
