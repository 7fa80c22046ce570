"""What the file commands say about bad files: `dve record --repair` and `dve export` of a
damaged or foreign file, `dve pdu decode` of input where nothing decodes; and help text."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from click.testing import CliRunner
from test_session_file import _three_chunks

from dve.cli import cli


def _run(*argv: str):
    return CliRunner().invoke(cli, list(argv))


def _session(tmp_path: Path, name: str, change) -> Path:
    data, _ = _three_chunks()
    path = tmp_path / name
    path.write_bytes(change(bytearray(data)))
    return path


def _flipped(data: bytearray) -> bytes:
    data[len(data) // 2] ^= 0xFF  # inside the second chunk: its CRC fails
    return bytes(data)


@pytest.mark.parametrize(("name", "content", "words"), [
    ("passwd", b"root:x:0:0:root:/root:/bin/bash\n", "not a dve session file"),
    ("cut.dvr", None, "runs past the end"),
])
def test_repair_of_a_foreign_or_headless_file_is_one_line(tmp_path: Path, name: str,
                                                          content: bytes | None,
                                                          words: str) -> None:
    path = tmp_path / name
    path.write_bytes(content if content is not None else _three_chunks()[0][:20])
    result = _run("record", "--repair", str(path))
    assert result.exit_code == 1, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit), \
        repr(result.exception)
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and words in lines[0] and str(path) in lines[0], result.output


def test_export_of_a_damaged_session_warns_as_inspect_does(tmp_path: Path) -> None:
    path = _session(tmp_path, "damaged.dvr", _flipped)
    inspected = _run("inspect", str(path))
    told = [line.split(None, 1)[1] for line in inspected.output.splitlines()
            if line.startswith("warning ")]
    assert any("CRC32" in line for line in told) and any("not closed" in line for line in told)
    exported = _run("export", str(path), "--jsonl", str(tmp_path / "out.jsonl"),
                    "--pcap", str(tmp_path / "out.pcap"))
    assert exported.exit_code == 0, exported.output
    warnings = [line for line in exported.stderr.splitlines() if line.startswith("warning: ")]
    assert warnings == [f"warning: {line}" for line in told]  # each once, for both outputs


def test_pdu_decode_fails_when_nothing_decodes_and_not_when_something_does(
        tmp_path: Path) -> None:
    foreign = tmp_path / "passwd"
    foreign.write_bytes(b"root:x:0:0:root:/root:/bin/bash\n")
    result = _run("pdu", "decode", str(foreign))
    assert result.exit_code == 1, result.output
    assert "0 PDUs decoded, 1 rejected" in result.stdout  # the summary stays
    assert "none of its 1 datagrams decoded" in result.stderr
    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps([{"pdu": "Heartbeat", "session_token": "00ff", "sequence": 3,
                                 "sent_time": 1.5}]))
    raw = tmp_path / "one.raw"
    assert _run("pdu", "encode", "--json", str(spec), "-o", str(raw)).exit_code == 0
    assert _run("pdu", "decode", str(raw)).exit_code == 0
    empty = tmp_path / "empty"
    empty.write_bytes(b"")
    assert _run("pdu", "decode", str(empty)).exit_code == 0  # no datagrams: nothing failed


def test_loadtest_help_shows_percent_signs_once() -> None:
    result = _run("loadtest", "--help")
    assert result.exit_code == 0 and "%%" not in result.output and "loss in %" in result.output


@pytest.mark.parametrize("name", ["", "a b", "''", "host/path", "user@host"])
def test_a_malformed_allow_origin_is_a_usage_error(name: str) -> None:
    result = _run("view", "--allow-origin", name)
    assert result.exit_code == 2 and f"{name!r} is not a host name" in result.output
