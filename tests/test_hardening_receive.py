"""Issue #24, item 1 and the receive paths: one hostile datagram or page command is one
counted reject, never a crash.

The datagram that took the server and every client down is an extension PDU whose msgpack
body nests about 1,000 deep (``{"v": [[[...]]]}``, about 1 kB): formatting its version
raised RecursionError. It is thrown here at the decoder, the AuthTrailer parser, the
clients' DatagramReader, the recorder, the replayer's control port and (as deep JSON) the
viewer's page socket, beside hypothesis-driven random and mutated input; the recorder is
also run for real against empty datagrams on the session group, which used to print a
traceback each.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import struct
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import msgpack
import pytest
from aiohttp import ClientSession, WSMsgType
from aiohttp.test_utils import TestClient, TestServer
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from dve.client import receiver as receiver_module
from dve.client.receiver import DatagramReader
from dve.client.rejects import Rejects
from dve.client.sessions.record import Recorder, RecordOptions, SessionSink
from dve.client.sessions.standin_server import ReplayServer
from dve.client.viewer.http import (
    MAX_COMMAND_DEPTH,
    PageHub,
    ViewerCommandError,
    parse_command,
    viewer_app,
)
from dve.client.viewer.origin import OriginPolicy
from dve.protocol import errors
from dve.protocol.auth import sign
from dve.protocol.codec import decode
from dve.protocol.extension import (
    EXTENSION_PDUS,
    MAX_BODY_DEPTH,
    AuthTrailerPdu,
    HeartbeatPdu,
    StatusRequestPdu,
)
from dve.protocol.header import HEADER, HEADER_SIZE, PduHeader
from dve.protocol.logs import EventLog, RateLimitedLog
from dve.protocol.pdus import EntityStatePdu
from dve.protocol.records import EntityId
from dve.protocol.session.auth import MAX_TRAILER_SIZE, AuthRejected, trailer_of
from dve.protocol.session_file import ipv4_int, load_records, scan
from dve.protocol.transport import MulticastConfig, open_send_socket

# ------------------------------------------------------------------ hostile datagrams


def extension(pdu_type: int, body: bytes) -> bytes:
    """An extension PDU (family 150) with ``body`` as its msgpack body."""
    header = PduHeader()._replace(pdu_type=pdu_type, protocol_family=150,
                                  length=HEADER_SIZE + len(body))
    return HEADER.pack(*header) + body


def nested(levels: int, kind: str = "list") -> Any:
    """An empty list inside ``levels`` lists or maps: ``levels + 1`` containers deep."""
    value: Any = []
    for _ in range(levels):
        value = [value] if kind == "list" else {"k": value}
    return value


def deep(pdu_type: int = HeartbeatPdu.PDU_TYPE, levels: int = 1000) -> bytes:
    """The datagram of issue #24: ``{"v": [[[...]]]}``, ``levels`` lists deep."""
    return extension(pdu_type, msgpack.packb({"v": nested(levels)}))


DEEP = deep()
TOKEN = b"t" * 16
BEAT_V = HeartbeatPdu.SCHEMA_VERSION


@pytest.mark.parametrize("pdu_type", sorted(EXTENSION_PDUS))
@pytest.mark.parametrize("levels", [MAX_BODY_DEPTH - 1, 100, 1000, 1021])
def test_deep_bodies_are_refused_as_too_deep(pdu_type: int, levels: int) -> None:
    # the top-level map and levels + 1 lists: at least MAX_BODY_DEPTH + 1 deep
    with pytest.raises(errors.NestingTooDeep) as info:
        decode(deep(pdu_type, levels))
    assert info.value.reason == "too_deep" and isinstance(info.value, errors.SchemaMismatch)
    assert len(str(info.value)) < 200


@pytest.mark.parametrize("where", ["version", "field", "key"])
def test_nesting_up_to_the_limit_reaches_the_schema_check(where: str) -> None:
    inner = nested(MAX_BODY_DEPTH - 2, "map")  # with the top-level map: exactly the limit
    body = {"version": {"v": inner}, "field": {"v": BEAT_V, "session_token": inner},
            "key": {"v": BEAT_V, "sequence": 1, "sent_time": 0.0, "session_token": b"",
                    "x": inner}}[where]
    with pytest.raises(errors.SchemaMismatch) as info:
        decode(extension(HeartbeatPdu.PDU_TYPE, msgpack.packb(body)))
    assert not isinstance(info.value, errors.NestingTooDeep)


@pytest.mark.parametrize("body", [
    {"v": "x" * 7000},                                    # a long version string
    {"v": BEAT_V, "k" * 7000: 1},                          # a long unknown field name
    {"v": BEAT_V, **{f"field{i}-" + "y" * 60: i for i in range(80)}},  # many unknown fields
    {"v": BEAT_V, "session_token": [b"z" * 100] * 60, "sequence": 1, "sent_time": 0.0},
], ids=["version", "long-name", "many-names", "wrong-type"])
def test_error_messages_do_not_show_untrusted_values(body: dict) -> None:
    with pytest.raises(errors.SchemaMismatch) as info:
        decode(extension(HeartbeatPdu.PDU_TYPE, msgpack.packb(body)))
    assert len(str(info.value)) < 300, str(info.value)[:400]


def test_huge_claimed_lengths_are_refused_before_allocating() -> None:
    for head in (b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff", b"\xdb\xff\xff\xff\xff",
                 b"\xc6\xff\xff\xff\xff"):
        with pytest.raises(errors.SchemaMismatch):
            decode(extension(HeartbeatPdu.PDU_TYPE, head))


def _containers(draw_depth: st.SearchStrategy[int]) -> st.SearchStrategy[bytes]:
    """Bodies with a chain of lists and maps ``depth`` long at a random place."""
    kinds = st.lists(st.sampled_from(["list", "map"]), min_size=1, max_size=4)

    @st.composite
    def build(draw: st.DrawFn) -> bytes:
        depth, pattern = draw(draw_depth), draw(kinds)
        value: Any = draw(st.one_of(st.none(), st.integers(-(2**63), 2**64 - 1),
                                    st.binary(max_size=4)))
        for i in range(depth):
            value = [value] if pattern[i % len(pattern)] == "list" else {"k": value}
        place = draw(st.sampled_from(["v", "session_token", "sequence", "extra"]))
        body = {"v": BEAT_V, "session_token": TOKEN, "sequence": 1, "sent_time": 0.0,
                place: value}
        return msgpack.packb(body)

    return build()


@settings(max_examples=150, deadline=None)
@given(body=_containers(st.one_of(st.integers(0, 40), st.integers(900, 1022))),
       pdu_type=st.sampled_from(sorted(EXTENSION_PDUS)))
def test_any_nesting_decodes_or_raises_a_protocol_error(body: bytes, pdu_type: int) -> None:
    try:
        decode(extension(pdu_type, body))
    except errors.ProtocolError as exc:
        assert len(str(exc)) < 300


# ------------------------------------------------------------------ the AuthTrailer


def test_trailer_of_refuses_a_deep_body_of_the_trailers_type_before_decoding() -> None:
    part = memoryview(deep(AuthTrailerPdu.PDU_TYPE))
    assert len(part) > MAX_TRAILER_SIZE
    with pytest.raises(AuthRejected, match="oversize_trailer"):
        trailer_of(part)


@pytest.mark.parametrize(("fields", "reason"), [
    ({"session_token": b"t" * 17, "counter": 1, "mac": b""}, "bad_trailer"),
    ({"session_token": TOKEN, "counter": 1, "mac": b"m" * 15}, "bad_trailer"),
    ({"session_token": TOKEN, "counter": -1, "mac": b""}, "bad_trailer"),
])
def test_trailer_fields_are_checked_strictly(fields: dict, reason: str) -> None:
    with pytest.raises(AuthRejected, match=reason):
        trailer_of(memoryview(AuthTrailerPdu(**fields).encode()))


def test_a_good_trailer_still_reads() -> None:
    datagram = sign(b"body", TOKEN, 7, b"secret")
    trailer = trailer_of(memoryview(datagram)[4:])
    assert trailer is not None and (trailer.session_token, trailer.counter) == (TOKEN, 7)


@settings(max_examples=300, deadline=None)
@given(body=st.binary(max_size=200) | _containers(st.integers(0, 30) | st.integers(900, 1021)))
@example(body=AuthTrailerPdu(session_token=TOKEN, counter=1, mac=b"m" * 15).encode()[12:])
def test_trailer_of_raises_only_auth_or_protocol_errors(body: bytes) -> None:
    part = memoryview(extension(AuthTrailerPdu.PDU_TYPE, body))
    try:
        trailer = trailer_of(part)
    except (AuthRejected, errors.ProtocolError):
        return
    assert trailer is not None and len(part) <= MAX_TRAILER_SIZE
    assert len(trailer.session_token) <= 16 and len(trailer.mac) in (0, 16)
    assert 0 <= trailer.counter < 2**64


@pytest.mark.netns
@pytest.mark.parametrize("secret", [None, "correct horse battery"])
async def test_the_real_server_survives_the_issue_datagrams(netns, secret: str | None) -> None:
    """The datagram as a Heartbeat and as an AuthTrailer (type 161, which used to be decoded
    before any mac was checked), alone and after a body: the server counts and drops them,
    and still admits a client."""
    import urllib.request

    from test_server_support import CONTROL, TestClient, run_server

    args = ["--tick-hz", "30", "--metrics-port", "9300"] + (["--secret", secret] if secret
                                                            else [])
    hostile = [DEEP, deep(AuthTrailerPdu.PDU_TYPE), HeartbeatPdu(
        session_token=TOKEN, sequence=1, sent_time=0.0).encode() + deep(AuthTrailerPdu.PDU_TYPE)]
    with run_server(netns, *args) as server:
        async with TestClient.connect("ok", secret=secret.encode() if secret else None) as ok:
            for _ in range(10):
                await ok.control.send(hostile, CONTROL)
            await asyncio.sleep(0.3)
            assert server.process.poll() is None, server.log()
            await ok.join()
            assert (await ok.heartbeat(2)).sequence == 2
        metrics = urllib.request.urlopen("http://127.0.0.1:9300/metrics", timeout=5).read()
        counted = [line for line in metrics.decode().splitlines()
                   if line.startswith('dve_rejects_total{reason="oversize_trailer"}')]
        assert counted and float(counted[0].split()[-1]) == 20, metrics.decode()[-3000:]
        assert "Traceback" not in server.log()


# ------------------------------------------------------------------ clients: DatagramReader


class Lines(logging.Handler):
    """The log lines of one test's own logger."""

    def __init__(self) -> None:
        super().__init__()
        self.events: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.events.append(record.getMessage())


def captured_rejects(clock: list[float] | None = None) -> tuple[Rejects, Lines]:
    """Rejects that log to a logger of their own (outside logging's registry)."""
    logger = logging.Logger("dve.test.rejects", logging.INFO)
    lines = Lines()
    logger.addHandler(lines)
    now = clock if clock is not None else [0.0]
    return Rejects(log=RateLimitedLog(EventLog(logger)), clock=lambda: now[0]), lines


def test_the_issue_datagram_is_one_counted_drop_for_a_client() -> None:
    assert 1000 <= len(DEEP) <= 1100  # the issue's size
    reader = DatagramReader()
    assert reader.read(DEEP) is None
    assert reader.read(b"".join([deep(levels=500), HeartbeatPdu(
        session_token=TOKEN, sequence=1, sent_time=0.0).encode()])) is None
    assert reader.drops == Counter({"too_deep": 2})


def test_any_exception_is_one_counted_drop_with_a_rate_limited_log(monkeypatch) -> None:
    clock = [100.0]
    rejects, lines = captured_rejects(clock)
    reader = DatagramReader(rejects)

    def broken(datagram: bytes) -> None:
        raise KeyError("a bug the bytes found")

    monkeypatch.setattr(receiver_module, "parse_datagram", broken)
    for _ in range(50):
        assert reader.read(b"anything") is None
    clock[0] += 10.0
    assert reader.read(b"anything") is None
    assert reader.drops == Counter({"unexpected_KeyError": 51}) and reader.dropped == 51
    assert lines.events == ["rejected_unexpected_KeyError"] * 2  # 50 within 5 s: one line


def _valid_datagrams() -> list[bytes]:
    state = EntityStatePdu(entity_id=EntityId(1, 1, 7)).encode()
    beat = HeartbeatPdu(session_token=TOKEN, sequence=3, sent_time=1.5).encode()
    status = StatusRequestPdu(nonce=4).encode()
    return [state, beat, state + beat, sign(status, TOKEN, 1, b"s"), DEEP]


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """A valid datagram (or the issue's) flipped, cut, grown or spliced; or random bytes."""
    if draw(st.integers(0, 4)) == 0:
        return draw(st.binary(max_size=1500))
    data = bytearray(draw(st.sampled_from(_valid_datagrams())))
    for _ in range(draw(st.integers(1, 6))):
        op = draw(st.sampled_from(["flip", "cut", "insert", "length"]))
        if op == "flip" and data:
            data[draw(st.integers(0, len(data) - 1))] = draw(st.integers(0, 255))
        elif op == "cut":
            del data[draw(st.integers(0, len(data))):]
        elif op == "insert":
            at = draw(st.integers(0, len(data)))
            data[at:at] = draw(st.binary(min_size=1, max_size=40))
        elif op == "length" and len(data) >= HEADER_SIZE:
            struct.pack_into(">H", data, 8, draw(st.integers(0, 0xFFFF)))
    return bytes(data)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(datagram=mutated())
@example(datagram=DEEP)
def test_reader_never_raises_and_counts_every_drop(datagram: bytes) -> None:
    reader = DatagramReader(captured_rejects()[0])
    parsed = reader.read(datagram)
    assert reader.dropped == (1 if parsed is None else 0)


# ------------------------------------------------------------------ the recorder


def _recorder(tmp_path: Path) -> Recorder:
    recorder = Recorder(RecordOptions(output=tmp_path / "r.dvr"), out=lambda _: None)
    recorder.rejects = Rejects(recorder.stats.rejects, log=captured_rejects()[0].log)
    recorder.sink = SessionSink(tmp_path / "r.dvr")
    return recorder


def test_recorder_replies_path_counts_the_issue_datagram(tmp_path: Path) -> None:
    recorder = _recorder(tmp_path)
    assert recorder._decode_reply(DEEP) is None
    assert recorder._decode_reply(b"") is None
    assert recorder.stats.rejects == Counter({"malformed_too_deep": 1, "malformed_bad_bundle": 1})
    recorder.sink.close(finish=False)


def test_recorder_counts_an_empty_datagram_and_records_the_rest(tmp_path: Path) -> None:
    recorder = _recorder(tmp_path)
    source = ipv4_int("127.0.0.1")
    for data in (b"", DEEP, b"", b"x"):
        recorder._add(1, source, 4000, ipv4_int("239.255.0.1"), 3000, data)
    assert recorder.stats.records == 2 and recorder.sink.encoder.pending == 2
    assert recorder.stats.rejects == Counter({"empty_datagram": 2})
    recorder.sink.close(finish=False)


@settings(max_examples=200, deadline=None, suppress_health_check=[
    HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
@given(datagram=mutated())
@example(datagram=DEEP)
@example(datagram=b"")
def test_recorder_paths_never_raise(tmp_path: Path, datagram: bytes) -> None:
    recorder = _recorder(tmp_path)
    try:
        pdus = recorder._decode_reply(datagram)
        assert (pdus is None) == (recorder.rejects.total == 1)
        recorder._add(1, 1, 1, 1, 1, datagram)
        assert recorder.stats.records + recorder.stats.rejects["empty_datagram"] == 1
    finally:
        recorder.sink.close(finish=False)


@pytest.mark.netns
async def test_recorder_group_socket_callback_never_raises(netns, tmp_path: Path) -> None:
    """Through a real socket and the event loop's reader callback, where an exception used
    to print a traceback per empty datagram and lose the rest of its batch."""
    recorder = _recorder(tmp_path)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    for level, option in ((socket.SOL_SOCKET, getattr(socket, "SO_TIMESTAMPNS", 35)),
                          (socket.IPPROTO_IP, getattr(socket, "IP_PKTINFO", 8))):
        sock.setsockopt(level, option, 1)
    loop = asyncio.get_running_loop()
    failures: list[dict] = []
    loop.set_exception_handler(lambda _loop, context: failures.append(context))
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        loop.add_reader(sock.fileno(), recorder._readable, sock, sock.getsockname()[1])
        for data in (b"", DEEP, b"", b"ok") * 5:
            sender.sendto(data, sock.getsockname())
        deadline = time.monotonic() + 5.0
        while recorder.stats.records < 10 and time.monotonic() < deadline:
            await asyncio.sleep(0.02)
        loop.remove_reader(sock.fileno())
    finally:
        loop.set_exception_handler(None)
        sender.close()
        sock.close()
        recorder.sink.close(finish=False)
    assert failures == []
    assert recorder.stats.records == 10 and recorder.stats.rejects == {"empty_datagram": 10}


@pytest.mark.netns
def test_dve_record_survives_empty_and_deep_datagrams(netns, tmp_path: Path) -> None:
    from test_server_support import SESSION_GROUP, run_server

    output = tmp_path / "session.dvr"
    with run_server(netns, "--tick-hz", "30"):
        recorder = netns.popen([sys.executable, "-m", "dve", "record", "-o", str(output),
                                "--duration", "6"], stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        sender = open_send_socket(MulticastConfig())
        try:
            deadline = time.monotonic() + 20.0
            while not output.exists() or output.stat().st_size == 0:
                assert recorder.poll() is None and time.monotonic() < deadline
                time.sleep(0.1)
            time.sleep(0.5)
            for _ in range(20):
                sender.sendto(b"", (SESSION_GROUP, 3000))
                sender.sendto(DEEP, (SESSION_GROUP, 3000))
                time.sleep(0.01)
            _, err = recorder.communicate(timeout=30)
        finally:
            sender.close()
            if recorder.poll() is None:
                recorder.kill()
                recorder.wait(5)
    assert recorder.returncode == 0, err
    assert "Traceback" not in err and "Exception in callback" not in err, err[-2000:]
    assert err.count("rejected_empty_datagram") == 1, err[-2000:]  # one line, rate-limited
    assert DEEP in _recorded(output)  # recorded as it came: the recorder decodes nothing


def _recorded(path: Path) -> list[bytes]:
    data = path.read_bytes()
    out = []
    for offset in scan(data).chunks["offset"].tolist():
        chunk = load_records(data, offset)
        out += [chunk.datagram(i) for i in range(len(chunk.flags))]
    return out


# ------------------------------------------------------------------ the replayer


def _replay_server() -> ReplayServer:
    """A replay's control handler with no replay behind it: every Join or StatusRequest
    that gets as far as the replay raises, which is the point."""
    server = ReplayServer(None, None, "tcp://127.0.0.1:1")  # type: ignore[arg-type]
    server.rejected = Rejects(server.rejects, log=captured_rejects()[0].log)
    return server


def test_replay_control_counts_the_issue_datagram_and_any_exception() -> None:
    server = _replay_server()
    server.handle(DEEP, ("127.0.0.1", 5000), 0.0)
    server.handle(deep(AuthTrailerPdu.PDU_TYPE), ("127.0.0.1", 5000), 0.0)
    server.handle(StatusRequestPdu(nonce=1).encode(), ("127.0.0.1", 5000), 0.0)
    assert server.rejects == {"malformed_too_deep": 1, "oversize_trailer": 1,
                              "unexpected_AttributeError": 1}


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(datagram=mutated())
@example(datagram=DEEP)
@example(datagram=StatusRequestPdu(nonce=1).encode())  # raises: no replay behind it
def test_replay_control_never_raises_and_counts_each_datagram(datagram: bytes) -> None:
    server = _replay_server()
    server.handle(datagram, ("127.0.0.1", 5000), 0.0)
    assert sum(server.rejects.values()) == 1


# ------------------------------------------------------------------ the viewer's page socket


@pytest.mark.parametrize("text", [
    "[" * 4000,
    '{"type": "focus", "position": ' + "[" * 2000 + "]" * 2000 + "}",
    json.dumps({"type": "focus", "position": nested(MAX_COMMAND_DEPTH)}),
    '{"type": "focus", "position": [NaN, 0, 0]}',
    '{"type": "focus", "position": [Infinity, 0, 0]}',
    '{"type": "focus", "position": [-Infinity, 0, 0]}',
    '{"type": "focus", "position": [1e999, 0, 0]}',
])
def test_deep_or_non_finite_commands_are_refused(text: str) -> None:
    with pytest.raises(ViewerCommandError):
        parse_command(text)


def test_brackets_inside_strings_do_not_count_as_nesting() -> None:
    command = parse_command(json.dumps({"type": "x", "text": "[{" * 500 + '"\\'}))
    assert command["text"].startswith("[{[{")


@settings(max_examples=300, deadline=None)
@given(text=st.text(max_size=300) | st.recursive(
    st.none() | st.booleans() | st.floats() | st.integers() | st.text(max_size=5),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=3), inner,
                                                                  max_size=3),
    max_leaves=30).map(lambda v: json.dumps({"type": "focus", "position": v})))
def test_parse_command_returns_a_command_or_refuses(text: str) -> None:
    try:
        command = parse_command(text)
    except ViewerCommandError:
        return
    assert isinstance(command, dict) and isinstance(command["type"], str)
    json.dumps(command, allow_nan=False)  # raises for any NaN or infinity let through


async def _until(condition, timeout: float = 2.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.01)


async def test_a_command_that_raises_is_one_reject_and_the_socket_stays_up() -> None:
    hub = PageHub()
    hub.rejects = Rejects(hub.rejected, log=captured_rejects()[0].log)
    seen: list[dict] = []

    async def commands(command: dict[str, Any]) -> None:
        if command["type"] == "crash":
            raise KeyError("a bug a page found")
        if command["type"] == "focus":
            from dve.client.viewer.main import _vector
            _vector(command, "position")
        seen.append(command)

    hostile = ["[" * 4000, '{"type": "focus", "position": [NaN, 1, 2]}',
               '{"type": "focus", "position": [1e999, 1, 2]}',
               '{"type": "focus", "position": [' + "9" * 400 + ', 1, 2]}',
               '{"type": "focus", "position": [1e300, 1, 2]}',
               '{"type": "crash"}', '{"type": "crash"}']
    async with TestClient(TestServer(viewer_app(hub, commands))) as http:
        ws = await http.ws_connect("/ws")
        for text in hostile:
            await ws.send_str(text)
            answer = json.loads((await ws.receive(2.0)).data)
            assert answer["type"] == "error"
        await ws.send_str(json.dumps({"type": "focus", "position": [1, 2, 3]}))
        await ws.send_str(json.dumps({"type": "ok"}))
        await _until(lambda: len(seen) == 2)
        assert not ws.closed
        await ws.close()
    assert hub.rejected == {"bad_command": 5, "unexpected_KeyError": 2}


# ------------------------------------------------------------------ Origin and Host (item 13)


@pytest.mark.parametrize(("headers", "allowed"), [
    ({}, True),
    ({"Origin": "http://127.0.0.1:{port}"}, True),
    ({"Origin": "http://localhost:{port}"}, True),
    ({"Host": "localhost:{port}", "Origin": "http://localhost:{port}"}, True),
    ({"Host": "[::1]:{port}", "Origin": "http://[::1]:{port}"}, True),
    ({"Origin": "http://evil.example"}, False),
    ({"Origin": "http://127.0.0.1:1"}, False),  # another port is another site
    ({"Origin": "null"}, False),
    ({"Origin": "file://"}, False),
    ({"Origin": "http://127.0.0.1:{port}.evil.example"}, False),
    ({"Host": "evil.example:{port}"}, False),  # DNS rebinding
    ({"Host": "127.0.0.1:1"}, False),
    ({"Host": "127.0.0.1:{port}@evil.example"}, False),
    ({"Host": "viewer.test"}, True),  # the --allow-origin name, any port
    ({"Host": "viewer.test:9", "Origin": "https://viewer.test"}, True),
    ({"Host": "proxy.test:{port}"}, False),  # allowed only on port 8443
    ({"Host": "proxy.test:8443", "Origin": "https://proxy.test:8443"}, True),
])
async def test_host_and_origin_are_checked(headers: dict[str, str], allowed: bool) -> None:
    hub = PageHub()
    hub.rejects = Rejects(hub.rejected, log=captured_rejects()[0].log)

    async def commands(command: dict[str, Any]) -> None:
        return None

    policy = OriginPolicy.of(["viewer.test", "proxy.test:8443"])
    async with TestClient(TestServer(viewer_app(hub, commands, origins=policy))) as http:
        port = http.port
        sent = {k: v.format(port=port) for k, v in headers.items()}
        page = await http.get("/", headers=sent)
        assert (page.status == 200) == allowed and (page.status == 403) != allowed
        if allowed:
            ws = await http.ws_connect("/ws", headers=sent)
            await ws.close()
        else:
            with pytest.raises(Exception, match="403"):
                await http.ws_connect("/ws", headers=sent)
    assert sum(hub.rejected.values()) == (0 if allowed else 2)
    assert len(hub.rejected) == (0 if allowed else 1)


@pytest.mark.netns
async def test_dve_view_refuses_other_sites(netns, tmp_path: Path) -> None:
    """The real `dve view` beside a real server: a page from http://evil.example (or a
    rebound name) gets 403 and no world; the viewer's own origin and the allowed name get
    the world over the socket."""
    from test_server_support import run_server

    log = tmp_path / "view.log"
    with run_server(netns, "--tick-hz", "30"), log.open("w") as out:
        view = netns.popen([sys.executable, "-m", "dve", "view", "--http-port", "8080",
                            "--allow-origin", "viewer.test", "--join-timeout", "20",
                            "--duration", "60"], stdout=out, stderr=subprocess.STDOUT)
        try:
            async with ClientSession() as http:
                await _viewer_up(http, view, log)
                for headers in ({"Origin": "http://evil.example"},
                                {"Host": "evil.example:8080"},
                                {"Host": "evil.example:8080", "Origin": "http://evil.example"}):
                    async with http.get("http://127.0.0.1:8080/", headers=headers) as page:
                        assert page.status == 403
                        assert "world" not in await page.text()
                    with pytest.raises(Exception, match="403"):
                        await http.ws_connect("http://127.0.0.1:8080/ws", headers=headers)
                for headers in ({"Origin": "http://127.0.0.1:8080"},
                                {"Host": "viewer.test:8080", "Origin": "http://viewer.test"}):
                    async with http.ws_connect("http://127.0.0.1:8080/ws",
                                               headers=headers) as ws:
                        message = await ws.receive(15.0)
                        assert message.type == WSMsgType.TEXT
                        assert json.loads(message.data)["type"] == "world"
        finally:
            view.terminate()
            view.wait(15)
    text = log.read_text()
    assert "Traceback" not in text, text[-3000:]
    assert "rejected_forbidden_origin" in text and "rejected_forbidden_host" in text, text
    final = next(line for line in text.splitlines() if line.startswith("final "))
    assert "page_rejects=6" in final, final


async def _viewer_up(http: ClientSession, view: subprocess.Popen, log: Path) -> None:
    deadline = time.monotonic() + 40.0
    while True:
        assert view.poll() is None, log.read_text()
        assert time.monotonic() < deadline, log.read_text()
        try:
            async with http.get("http://127.0.0.1:8080/") as page:
                if page.status == 200:
                    return
        except OSError:
            pass
        await asyncio.sleep(0.2)
