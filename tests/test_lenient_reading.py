"""What dve reads from other software (issue #17): DIS versions 4 to 7, unknown PDU types
shown as "unknown type N", and the lenient reading of captures (``trailing_bytes``,
``length_mismatch``, ``unpadded_datum``) in ``dve pdu decode``, ``inspect``, ``export`` and
``replay``, while the live paths stay strict.
"""

from __future__ import annotations

import json
import math
import struct
from collections import Counter
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_cli_pdu import dve
from test_record_replay import _options, _Sink

from dve.client.receiver import parse_datagram
from dve.client.sessions.inspect import export_jsonl, export_pcap, summarise
from dve.client.sessions.replay_schedule import Replayer
from dve.protocol import errors
from dve.protocol.batch import decode_entity_states
from dve.protocol.codec import decode, decode_datagram, encode
from dve.protocol.header import DIS_VERSION, READABLE_VERSIONS, parse_header
from dve.protocol.jsonio import pdu_name, pdu_to_json
from dve.protocol.lenient import Leniency, UnknownPdu, read_datagram
from dve.protocol.pcap import read_udp_payloads, write_pcap
from dve.protocol.pdus import STANDARD_PDUS, EntityStatePdu, SetDataPdu, SignalPdu
from dve.protocol.records import EntityId, FixedDatum, VariableDatum

import pdu_strategies as ps

DATA = Path(__file__).parent / "data" / "open-dis-python"
ESPDU = encode(EntityStatePdu(entity_id=EntityId(1, 2, 3)))


def _with_length(data: bytes, length: int) -> bytes:
    return data[:8] + struct.pack(">H", length) + data[10:]


def _unpadded(data: bytes, cut: int) -> bytes:
    """``data`` without its last ``cut`` (padding) bytes, the Length field agreeing."""
    return _with_length(data[:-cut], len(data) - cut)


def _versioned(data: bytes, version: int) -> bytes:
    return bytes([version]) + data[1:]


#: Application Control (type 200, SISO-REF-010's experimental range), a type dve does not
#: implement: a 12-byte header and a 20-byte body.
APPLICATION_CONTROL = struct.pack(">BBBBIHBB", 7, 1, 200, 5, 0, 32, 0, 0) + bytes(range(20))
SET_DATA = encode(SetDataPdu(fixed_datums=[FixedDatum(7, 8)],
                             variable_datums=[VariableDatum(0x1234, b"vbs cmd")]))
SIGNAL = encode(SignalPdu(entity_id=EntityId(1, 2, 3), data=b"hello"))

#: Each case: the datagram and the warning it is forgiven with (None: no warning).
CASES: dict[str, tuple[bytes, str | None]] = {
    "trailing bytes": (ESPDU + b"\0\0\0\0\0", "trailing_bytes"),
    "length field 0": (_with_length(ESPDU, 0), "length_mismatch"),
    "length field too big": (_with_length(ESPDU, 150) + bytes(6), "length_mismatch"),
    "unpadded datum": (_unpadded(SET_DATA, 1), "unpadded_datum"),
    "unpadded signal": (_unpadded(SIGNAL, 3), "unpadded_datum"),
    "application control": (APPLICATION_CONTROL, None),
}
FORGIVEN = {"trailing_bytes": 1, "length_mismatch": 2, "unpadded_datum": 2}


# --- DIS versions -----------------------------------------------------------------------


def test_versions_4_to_7_are_read_and_7_is_written() -> None:
    assert {4, 5, 6, 7} == READABLE_VERSIONS and DIS_VERSION == 7
    for cls in STANDARD_PDUS.values():
        data = encode(cls())
        assert data[0] == 7  # encode stays 7
        for version in (4, 5, 6, 7):
            old = _versioned(data, version)
            pdu = decode(old)
            assert type(pdu) is cls and pdu.header.protocol_version == version
            assert encode(pdu) == old  # kept as received
            assert parse_header(old).protocol_version == version
    block = b"".join(_versioned(ESPDU, v) for v in (4, 5, 6, 7))
    assert decode_entity_states(block).entity_id.tolist() == [[1, 2, 3]] * 4


@pytest.mark.parametrize("version", [0, 3, 8, 255])
def test_other_versions_are_rejected(version: int) -> None:
    with pytest.raises(errors.BadVersion, match="reads 4 to 7"):
        decode(_versioned(ESPDU, version))
    with pytest.raises(errors.BadVersion):
        decode_entity_states(_versioned(ESPDU, version))


# --- the strict paths -------------------------------------------------------------------


@pytest.mark.parametrize("case", [c for c, (_, w) in CASES.items() if w], ids=str)
def test_live_paths_stay_strict(case: str) -> None:
    """The codec the server's inbound path uses, and the clients' datagram parser, reject
    every case a lenient read forgives."""
    datagram, _ = CASES[case]
    with pytest.raises(errors.ProtocolError):
        decode_datagram(datagram)
    with pytest.raises(errors.ProtocolError):
        parse_datagram(datagram)


def test_unknown_type_stays_a_rejection_on_the_live_paths() -> None:
    with pytest.raises(errors.UnknownPduType):
        decode_datagram(APPLICATION_CONTROL)


# --- the lenient read -------------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=str)
def test_each_case_reads_with_its_warning(case: str) -> None:
    datagram, warning = CASES[case]
    leniency = Leniency()
    read = read_datagram(datagram, leniency)
    assert not [p for p in read.parts if isinstance(p.item, errors.ProtocolError)]
    assert dict(leniency.counts) == ({warning: 1} if warning else {})
    assert [f.name for f in read.forgiven] == ([warning] if warning else [])
    for part in read.parts:  # the repaired bytes are a strict PDU
        if isinstance(part.item, UnknownPdu):
            assert part.item.encode() == datagram
        else:
            assert decode(part.data) == part.item


def test_a_bad_pdu_inside_a_bundle_rejects_only_itself() -> None:
    bad = _versioned(ESPDU, 3)
    read = read_datagram(ESPDU + bad + ESPDU, Leniency())
    assert [type(p.item).__name__ for p in read.parts] == [
        "EntityStatePdu", "BadVersion", "EntityStatePdu"]


def test_the_lengths_layout_is_used_only_when_it_decodes_completely() -> None:
    truncated = _with_length(ESPDU[:100], 144)  # the layout needs 144 bytes: not there
    (part,) = read_datagram(truncated, Leniency()).parts
    assert isinstance(part.item, errors.BadBundle)


@given(st.binary(max_size=200), st.sampled_from(sorted(CASES)))
@settings(max_examples=300, deadline=None)
def test_any_bytes_are_read_without_raising(junk: bytes, case: str) -> None:
    for datagram in (junk, CASES[case][0] + junk, junk + CASES[case][0]):
        read = read_datagram(datagram, Leniency())
        assert sum(p.size for p in read.parts) <= len(datagram)


# --- dve pdu decode ---------------------------------------------------------------------


def _pcap(tmp_path: Path, datagrams: list[bytes], name: str = "other.pcap") -> Path:
    path = tmp_path / name
    path.write_bytes(write_pcap([(1000.0 + i * 0.01, d) for i, d in enumerate(datagrams)],
                                src=("10.1.2.3", 3000), dst=("239.255.0.1", 3000)))
    return path


def _decode_json(path: Path) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    done = dve("pdu", "decode", "--json", str(path))
    assert done.returncode == 0, done.stderr
    lines = [json.loads(line) for line in done.stdout.splitlines()]
    return lines[:-1], lines[-1]["summary"]


def test_pdu_decode_forgives_and_names_each_case(tmp_path: Path) -> None:
    capture = _pcap(tmp_path, [d for d, _ in CASES.values()])
    lines, summary = _decode_json(capture)
    assert summary["rejected"] == {}
    assert summary["warnings"] == FORGIVEN
    assert summary["pdus"] == {"EntityState": 3, "SetData": 1, "Signal": 1,
                               "unknown type 200": 1}
    unknown = next(line for line in lines if line.get("pdu") == "unknown type 200")
    assert unknown["header"]["protocol_family"] == 5 and unknown["body"] == bytes(range(20)).hex()
    assert sorted(line["warning"] for line in lines if "warning" in line) == sorted(
        name for name, n in FORGIVEN.items() for _ in range(n))
    text = dve("pdu", "decode", str(capture)).stdout.decode()
    assert "WARNING trailing_bytes: 5 bytes after the last PDU" in text
    assert "unknown type 200 family=5" in text and "REJECTED" not in text
    assert "warning unpadded_datum" in text
    # decode --json feeds encode: the unknown type comes back byte for byte, the rest repaired
    spec = tmp_path / "spec.jsonl"
    spec.write_text("\n".join(json.dumps(line) for line in lines))
    raw = tmp_path / "again.raw"
    assert dve("pdu", "encode", "--json", str(spec), "-o", str(raw)).returncode == 0
    _, summary = _decode_json(raw)
    assert summary["rejected"] == {} and summary["warnings"] == {}
    assert APPLICATION_CONTROL in raw.read_bytes()


def test_open_dis_set_data_decodes_and_without_padding_is_forgiven(tmp_path: Path) -> None:
    """The open-dis-python fixtures (DIS 6, their datums padded after all) decode strictly;
    the same Set Data without the padding of its last datum (what issue #17 reports from
    open-dis writers) is rejected strictly and decoded by the tool with an
    ``unpadded_datum`` warning."""
    multi = (DATA / "SetDataPdu-multi-variable-datums.raw").read_bytes()
    script = (DATA / "SetDataPdu-vbs-script-cmd.raw").read_bytes()
    assert [d.value for d in decode(multi).variable_datums] == [b"versionNumber"] * 3
    assert decode(script).variable_datums[0].value == b"allunits"
    unpadded = _unpadded(multi, 3)  # 104 bits: 13 bytes and 3 of padding
    with pytest.raises(errors.UnpaddedDatum):
        decode(unpadded)
    raw = tmp_path / "setdata.raw"
    raw.write_bytes(unpadded + script)
    lines, summary = _decode_json(raw)
    assert summary["pdus"] == {"SetData": 2} and summary["rejected"] == {}
    assert summary["warnings"] == {"unpadded_datum": 1}
    assert lines[0]["variable_datums"] == pdu_to_json(decode(multi))["variable_datums"]
    assert [(line["warning"], line["offset"]) for line in lines if "warning" in line] == [
        ("unpadded_datum", 0)]


# --- inspect, export, replay ------------------------------------------------------------


def test_inspect_counts_unknown_types_and_warnings(tmp_path: Path) -> None:
    capture = _pcap(tmp_path, [d for d, _ in CASES.values()])
    summary = summarise(capture, out=lambda _: None)
    assert dict(summary.leniency.counts) == FORGIVEN
    assert summary.not_dis == 0 and summary.pdus == 6
    assert summary.by_type == {"EntityState": 3, "SetData": 1, "Signal": 1,
                               "unknown type 200": 1}
    text = "\n".join(summary.lines())
    assert "unknown type 200" in text and "trailing_bytes 1 (read leniently)" in text


def test_export_writes_repaired_pdus_and_reports_the_warnings(tmp_path: Path) -> None:
    capture = _pcap(tmp_path, [d for d, _ in CASES.values()])
    said: list[str] = []
    assert export_pcap(capture, tmp_path / "out.pcap", out=said.append) == 6
    assert said == ["2 length_mismatch (read leniently)", "1 trailing_bytes (read leniently)",
                    "2 unpadded_datum (read leniently)"]
    payloads = [r.payload for r in read_udp_payloads((tmp_path / "out.pcap").read_bytes()).records]
    assert payloads[-1] == APPLICATION_CONTROL  # passed on as it came
    for payload in payloads[:-1]:  # every other PDU is now one the strict codec reads
        decode(payload)
    assert export_jsonl(capture, tmp_path / "out.jsonl", out=lambda _: None) == 6
    lines = [json.loads(x) for x in (tmp_path / "out.jsonl").read_text().splitlines()]
    assert not [line for line in lines if "error" in line]
    assert [line["pdu"] for line in lines][-1] == "unknown type 200"


async def test_replay_counts_the_warnings_and_sends_every_datagram_untouched(
        tmp_path: Path) -> None:
    datagrams = [d for d, _ in CASES.values()]
    capture = _pcap(tmp_path, datagrams)
    sink = _Sink()
    replayer = Replayer(capture, _options(sink, speed=math.inf, rewrite_timestamps=False))
    stats = await replayer.run()
    assert dict(stats.leniency.counts) == FORGIVEN
    assert stats.records == 6 and stats.pdus == 6
    assert sink.take() == datagrams  # byte for byte, Application Control included


async def test_replay_rewrites_the_exercise_of_leniently_read_pdus(tmp_path: Path) -> None:
    capture = _pcap(tmp_path, [CASES["trailing bytes"][0], APPLICATION_CONTROL])
    sink = _Sink()
    await Replayer(capture, _options(sink, speed=math.inf, exercise=9)).run()
    first, control = sink.take()
    assert first[1] == 9 and first[12:] == CASES["trailing bytes"][0][12:]
    assert control[1] == 9 and control[12:] == APPLICATION_CONTROL[12:]  # body untouched


# --- done when: every PDU type dve implements, in versions 5, 6 and 7 -------------------


_KWARGS = ps.pdu_kwargs()


@given(st.data())
@settings(max_examples=3, deadline=None)
def test_a_capture_of_every_pdu_type_in_versions_5_6_7_decodes_without_rejection(
        tmp_path_factory: pytest.TempPathFactory, data: Any) -> None:
    """Every registered type (hypothesis-drawn fields), plus the other software's PDUs of
    ``tests/data``, each in versions 5, 6 and 7: ``dve pdu decode`` rejects none."""
    pdus = [encode(cls(**data.draw(_KWARGS[cls])) if cls in _KWARGS else cls())
            for cls in STANDARD_PDUS.values()]
    foreign = [path.read_bytes() for path in sorted(DATA.glob("*.raw"))]
    datagrams = [_versioned(pdu, version) for version in (5, 6, 7) for pdu in pdus + foreign]
    capture = _pcap(tmp_path_factory.mktemp("mix"), datagrams)
    _, summary = _decode_json(capture)
    assert summary["rejected"] == {} and summary["warnings"] == {}
    expected = Counter(pdu_name(cls) for cls in STANDARD_PDUS.values())
    expected.update(pdu_name(type(decode(pdu))) for pdu in foreign)
    assert summary["pdus"] == {name: 3 * n for name, n in expected.items()}


def test_inspect_checks_entity_states_with_variable_parameters(tmp_path: Path) -> None:
    """An Entity State's size is its variable parameters' (20 of them: 464 bytes); one
    whose Length field says otherwise is forgiven as ``length_mismatch``."""
    from dve.protocol.records import VariableParameter

    articulated = encode(EntityStatePdu(variable_parameters=[VariableParameter()] * 20))
    capture = _pcap(tmp_path, [articulated, _with_length(articulated, 144) + bytes(4)])
    summary = summarise(capture, out=lambda _: None)
    assert summary.by_type == {"EntityState": 2}
    assert dict(summary.leniency.counts) == {"length_mismatch": 1, "trailing_bytes": 1}


def test_an_opendis_pdu_whose_length_was_never_set_is_forgiven() -> None:
    """opendis 1.0 never computes the Length field: a PDU built without setting it goes
    out with Length 0. Strictly a rejection; leniently a ``length_mismatch``."""
    import io

    dis7 = pytest.importorskip("opendis.dis7")
    from opendis.DataOutputStream import DataOutputStream

    theirs = dis7.SetDataPdu(fixedDatumRecords=[],
                             variableDatumRecords=[dis7.VariableDatum(1, 24, list(b"abc"))])
    theirs.pduType, theirs.protocolFamily, theirs.pduStatus = 19, 5, 0
    out = io.BytesIO()
    theirs.serialize(DataOutputStream(out))
    data = out.getvalue()
    assert data[8:10] == b"\0\0"
    with pytest.raises(errors.LengthMismatch):
        decode(data)
    leniency = Leniency()
    (part,) = read_datagram(data, leniency).parts
    assert part.item == SetDataPdu(variable_datums=[VariableDatum(1, b"abc")],
                                   header=part.item.header)
    assert dict(leniency.counts) == {"length_mismatch": 1}
