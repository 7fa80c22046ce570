"""`dve pdu decode` / `dve pdu encode` through the real console script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from dve.protocol.codec import decode_datagram
from dve.protocol.pcap import read_udp_payloads

SPEC = [
    {
        "pdu": "EntityState",
        "entity_id": {"site": 1, "application": 2, "entity": 3},
        "location": {"x": 10.5, "y": 2.0, "z": -1.0},
        "marking": {"character_set": 1, "text": "CRATE1"},
    },
    {"pdu": "Signal", "data": "68656c6c6f", "data_length": 36},
    {"pdu": "Heartbeat", "session_token": "00ff", "sequence": 3, "sent_time": 1.5},
    {
        "pdu": "TransferOwnership",
        "record_sets": [
            {
                "record_id": 1,
                "serial_number": 2,
                "record_length": 8,
                "record_count": 2,
                "values": "abcd",
            }
        ],
    },
]


def dve(*args: str, stdin: bytes | None = None) -> subprocess.CompletedProcess[bytes]:
    return subprocess.run(
        [sys.executable, "-m", "dve", *args], input=stdin, capture_output=True, timeout=60
    )


@pytest.fixture
def spec_file(tmp_path: Path) -> Path:
    path = tmp_path / "spec.json"
    path.write_text(json.dumps(SPEC))
    return path


def test_encode_then_decode_json_round_trips_every_field(spec_file: Path, tmp_path: Path) -> None:
    raw = tmp_path / "out.bin"
    done = dve("pdu", "encode", "--json", str(spec_file), "-o", str(raw))
    assert done.returncode == 0, done.stderr
    assert [type(p).__name__ for p in decode_datagram(raw.read_bytes())] == [
        "EntityStatePdu",
        "SignalPdu",
        "HeartbeatPdu",
        "TransferOwnershipPdu",
    ]
    decoded = dve("pdu", "decode", "--json", str(raw))
    assert decoded.returncode == 0, decoded.stderr
    lines = [json.loads(line) for line in decoded.stdout.splitlines()]
    assert lines[-1]["summary"]["pdus"] == {
        "EntityState": 1,
        "Signal": 1,
        "Heartbeat": 1,
        "TransferOwnership": 1,
    }
    assert lines[0]["location"] == {"x": 10.5, "y": 2.0, "z": -1.0}
    assert lines[0]["marking"]["text"] == "CRATE1"
    assert lines[1]["data_length"] == 36
    # decode --json output feeds straight back into encode and gives the same bytes
    again = tmp_path / "again.bin"
    jsonl = tmp_path / "decoded.jsonl"
    jsonl.write_bytes(decoded.stdout)
    assert dve("pdu", "encode", "--json", str(jsonl), "-o", str(again)).returncode == 0
    assert again.read_bytes() == raw.read_bytes()


def test_encode_pcap_is_a_valid_capture_that_decode_reads(spec_file: Path, tmp_path: Path) -> None:
    pcap = tmp_path / "out.pcap"
    assert dve("pdu", "encode", "--json", str(spec_file), "--pcap", str(pcap)).returncode == 0
    capture = read_udp_payloads(pcap.read_bytes())
    assert [r.dst_port for r in capture.records] == [3000]
    done = dve("pdu", "decode", str(pcap))
    text = done.stdout.decode()
    assert done.returncode == 0
    assert "127.0.0.1:3000→239.255.0.1:3000" in text
    assert "4 PDUs decoded, 0 rejected" in text


def test_decode_hex_stdin_counts_rejections_without_failing() -> None:
    good = dve("pdu", "encode", "--json", "-", stdin=json.dumps(SPEC[:1]).encode()).stdout
    bad_version = "06" + good.decode().strip()[2:]  # version 6 reads; 9 does not
    bad = "09" + good.decode().strip()[2:]
    stdin = f"# a comment\n{good.decode()}{bad_version}\n{bad}\nffff\n".encode()
    done = dve("pdu", "decode", "--json", "-", stdin=stdin)
    assert done.returncode == 0, done.stderr
    summary = json.loads(done.stdout.splitlines()[-1])["summary"]
    assert summary["pdus"] == {"EntityState": 2}
    assert summary["rejected"] == {"bad_version": 1, "bad_bundle": 1}


def test_raw_stream_with_damaged_tail_keeps_the_good_pdus(spec_file: Path, tmp_path: Path) -> None:
    raw = tmp_path / "out.bin"
    dve("pdu", "encode", "--json", str(spec_file), "-o", str(raw))
    damaged = tmp_path / "damaged.bin"
    damaged.write_bytes(raw.read_bytes() + b"\x07\x01\x01\x01garbage")
    done = dve("pdu", "decode", "--json", str(damaged))
    summary = json.loads(done.stdout.splitlines()[-1])["summary"]
    assert done.returncode == 0
    assert sum(summary["pdus"].values()) == 4
    assert summary["rejected"] == {"bad_bundle": 1}


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["pdu", "decode", "/nonexistent/file"], 1, b"cannot read"),
        (["pdu", "encode"], 2, b"Missing option"),
        (["pdu", "bogus"], 2, b"No such command"),
    ],
)
def test_exit_codes_and_one_line_errors(args: list[str], code: int, message: bytes) -> None:
    done = dve(*args)
    assert done.returncode == code
    assert message in done.stderr
    assert b"Traceback" not in done.stderr


def test_bad_spec_is_a_one_line_error(tmp_path: Path) -> None:
    spec = tmp_path / "bad.json"
    spec.write_text(json.dumps([{"pdu": "EntityState", "location": {"x": "far"}}]))
    done = dve("pdu", "encode", "--json", str(spec))
    assert done.returncode == 1
    assert b"EntityState.location.x: expected a number" in done.stderr
    assert b"Traceback" not in done.stderr


def test_help_lists_subcommands() -> None:
    done = dve("--help")
    assert done.returncode == 0
    assert b"pdu" in done.stdout
