"""Record a live `dve server` session with two bots in a private namespace, then: replay it
at 10x and 1x and compare the stream with the file, let an observer late-join the replay
and see the bots where it saw them live, inspect and replay a recorder killed with
SIGKILL, and round-trip the recording through a pcap that tshark reads as DIS."""

from __future__ import annotations

import asyncio
import contextlib
import math
import random
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from test_client_e2e import drive

from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.console.bots import Circle, Wander
from dve.client.sessions.record import GroupTap, selected_groups
from dve.client.sessions.replay_cli import ReplayOptions
from dve.client.sessions.replay_schedule import Replayer
from dve.protocol.session_file import (
    FLAG_UNICAST,
    SessionFileError,
    chunk_from_datagrams,
    index_pdus,
    load_records,
    scan,
)

from test_server_support import run_server

pytestmark = pytest.mark.netns
LIVE_S = 6.0
THRESHOLD = 1.0  # m: the server's dead-reckoning position threshold
PYTHON = [sys.executable, "-m", "dve"]


def _recorded(path: Path) -> list[tuple[int, int, bytes]]:
    """(time ns, group, datagram) of every multicast record, in time order."""
    data = path.read_bytes()
    out = []
    for offset in scan(data).chunks["offset"].tolist():
        chunk = load_records(data, offset)
        for i in np.flatnonzero((chunk.flags & FLAG_UNICAST) == 0).tolist():
            out.append((int(chunk.time_ns[i]), int(chunk.dst_addr[i]), chunk.datagram(i)))
    return sorted(out, key=lambda r: r[0])


def _masked(datagrams: list[bytes]) -> list[bytes]:
    """The datagrams with every PDU's timestamp zeroed (the field a replay rewrites)."""
    chunk = chunk_from_datagrams((0, 0, 0, 0, 0, d, 0) for d in datagrams)
    pdus = index_pdus(chunk)
    payload = chunk.payload.copy()
    payload[(pdus.start[:, None] + np.arange(4, 8)).ravel()] = 0
    starts = chunk.starts.tolist()
    return [payload[a:a + len(d)].tobytes() for a, d in zip(starts, datagrams, strict=True)]


class Tap:
    """Every datagram on the recorded groups, with kernel receive times (the recorder's
    own socket machinery)."""

    def __init__(self, pairs: list[tuple[str, int]]) -> None:
        self.tap = GroupTap("127.0.0.1", 16 << 20)
        self.tap.join_all(pairs)
        self.got: list[tuple[int, int, bytes]] = []
        loop = asyncio.get_running_loop()
        for sock, port in self.tap.sockets:
            loop.add_reader(sock.fileno(), self.tap.drain, sock, port, 0, self._add)

    def _add(self, t: int, _src: int, _sport: int, dst: int, _dport: int, data: bytes) -> None:
        self.got.append((t, dst, data))

    def close(self) -> list[tuple[int, int, bytes]]:
        loop = asyncio.get_running_loop()
        for sock, port in self.tap.sockets:
            loop.remove_reader(sock.fileno())
            while self.tap.drain(sock, port, 0, self._add):
                pass
        self.tap.close()
        return sorted(self.got, key=lambda r: r[0])


async def _header_of(path: Path):
    """The header of a recording once its recorder has written it (bounded wait)."""
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size > 64:
            with contextlib.suppress(SessionFileError):
                return scan(path.read_bytes()).header
        await asyncio.sleep(0.1)
    raise AssertionError(f"{path} got no header")


async def _watch(observer: Client, keys: list[int], clock, until: float,
                 out: dict[int, list[tuple[float, np.ndarray]]]) -> None:
    """Sample where ``observer`` sees each of ``keys`` (session time from ``clock``)."""
    while time.monotonic() < until:
        frame = observer.frame()
        for key in keys:
            row = frame.find(key)
            if row >= 0:
                out.setdefault(key, []).append((clock(), frame.position[row].copy()))
        await asyncio.sleep(0.1)


async def test_record_replay_inspect_export(netns, tmp_path: Path) -> None:
    live_path, killed_path = tmp_path / "live.dvr", tmp_path / "killed.dvr"
    live_view: dict[int, list[tuple[float, np.ndarray]]] = {}
    with run_server(netns, "--tick-hz", "30"):
        base = ClientConfig(join_timeout=20.0, snapshot_timeout=10.0, wants_avatar=True)
        bots = [Client(replace(base, name=name)) for name in ("ann", "bob")]
        observer = Client(replace(base, name="watch", wants_avatar=False))
        for client in (*bots, observer):
            await client.start()
        recorder = netns.popen([*PYTHON, "record", "-o", str(live_path), "--duration",
                                str(LIVE_S + 2.0)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        doomed = netns.popen([*PYTHON, "record", "-o", str(killed_path)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        bounded = netns.popen([*PYTHON, "record", "-o", str(tmp_path / "small.dvr"),
                               "--max-size", "12k", "--duration", str(LIVE_S + 2.0)],
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        rotating = netns.popen([*PYTHON, "record", "-o", str(tmp_path / "parts.dvr"),
                                "--rotate-seconds", "1.5", "--duration", str(LIVE_S + 2.0)],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        header = await _header_of(live_path)
        await _header_of(killed_path)
        keys = [c.avatar_key for c in bots]

        def live_clock() -> float:
            return time.time() - header.start_time

        async def kill_later() -> float:
            await asyncio.sleep(3.0)
            doomed.send_signal(signal.SIGKILL)
            return time.time()

        results = await asyncio.gather(
            drive(bots[0], Wander(rng=random.Random(3)), LIVE_S),
            drive(bots[1], Circle(radius=2.0), LIVE_S),
            _watch(observer, keys, live_clock, time.monotonic() + LIVE_S, live_view),
            kill_later())
        killed_at = results[3]
        output = recorder.communicate(timeout=20)[0].decode()
        assert recorder.returncode == 0, output
        doomed.wait(5)
        small = bounded.communicate(timeout=20)[0].decode()
        parts = rotating.communicate(timeout=20)[0].decode()
        for client in (*bots, observer):
            await client.close()
    # --max-size stops before the bound with a closed file; --rotate-seconds makes parts
    # that each start from the world as the previous one left it
    assert "stopped: size limit" in small, small
    size = (tmp_path / "small.dvr").stat().st_size
    assert size <= 12 * 1024 and scan((tmp_path / "small.dvr").read_bytes()).closed
    files = sorted(tmp_path.glob("parts-*.dvr"))
    assert len(files) >= 2, parts
    for number, path in enumerate(files, 1):
        part = scan(path.read_bytes())
        assert part.closed and part.header.part == number
        assert part.header.start_state.entities >= 50
    recorded = _recorded(live_path)
    found = scan(live_path.read_bytes())
    assert found.closed and not found.damage and len(recorded) > 20
    pairs = selected_groups(found.header.group_plan, ClientConfig(), (), None)

    # 10x: the same datagrams in the same order, only the timestamps differ
    tap = Tap(pairs)
    fast = Replayer(live_path, ReplayOptions(speed=10.0, serve=False))
    began = time.monotonic()
    stats = await fast.run()
    wall = time.monotonic() - began
    got = tap.close()
    duration = (recorded[-1][0] - recorded[0][0]) / 1e9
    assert stats.records == len(recorded) == len(got)
    assert _masked([d for _, _, d in got]) == _masked([d for _, _, d in recorded])
    assert [g for _, g, _ in got] == [g for _, g, _ in recorded]
    assert duration / 10 * 0.8 < wall < duration / 10 + 1.0

    # 1x, serving late joiners: an observer joins the replay and sees the bots move where
    # the live observer saw them
    tap = Tap(pairs)
    replayer = Replayer(live_path, ReplayOptions(speed=1.0))
    replay_view: dict[int, list[tuple[float, np.ndarray]]] = {}
    task = asyncio.create_task(replayer.run())
    await asyncio.sleep(0.3)
    async with Client(replace(base, name="late", wants_avatar=False)) as late:
        await _watch(late, keys, lambda: replayer.position, time.monotonic() + duration - 1.0,
                     replay_view)
    await task
    got = tap.close()
    assert replayer.stats.late_joins == 1
    compared = 0
    for key in keys:
        live_t = np.array([t for t, _ in live_view[key]])
        live_p = np.array([p for _, p in live_view[key]])
        for t, position in replay_view.get(key, []):
            if live_t[0] + 0.5 < t < live_t[-1]:
                seen = [np.interp(t, live_t, live_p[:, axis]) for axis in range(3)]
                assert np.linalg.norm(position - seen) < THRESHOLD, (key, t)
                compared += 1
    assert compared > 20
    replayed = np.diff([t for t, _, _ in got]) / 1e6
    original = np.diff([t for t, _, _ in recorded]) / 1e6
    assert len(replayed) == len(original)
    assert np.median(np.abs(replayed - original)) < 2.0  # ms

    # SIGKILL: inspect and replay read up to the last whole chunk (at most ~1 s lost)
    killed = scan(killed_path.read_bytes())
    assert not killed.closed and killed.records > 0
    assert killed.duration_ns / 1e9 > killed_at - killed.header.start_time - 1.2
    shown = subprocess.run([*PYTHON, "inspect", str(killed_path)], capture_output=True,
                           text=True, timeout=60)
    assert shown.returncode == 0 and "not closed" in shown.stdout, shown.stdout + shown.stderr
    assert "EntityState" in shown.stdout
    again = subprocess.run([*PYTHON, "replay", str(killed_path), "--speed", "max", "--no-serve",
                            "--quiet"], capture_output=True, text=True, timeout=60)
    assert again.returncode == 0 and f"replayed {killed.records - _unicast(killed_path)} " \
        "datagrams" in again.stdout, again.stdout + again.stderr

    fixed = subprocess.run([*PYTHON, "record", "--repair", str(killed_path)],
                           capture_output=True, text=True, timeout=60)
    assert fixed.returncode == 0 and f"{killed.records} records indexed" in fixed.stdout, fixed
    assert scan(killed_path.read_bytes()).closed

    # pcap round trip: every PDU a datagram tshark decodes as DIS, replayed back unchanged
    pcap = tmp_path / "live.pcap"
    exported = subprocess.run([*PYTHON, "export", str(live_path), "--pcap", str(pcap)],
                              capture_output=True, text=True, timeout=60)
    assert exported.returncode == 0, exported.stderr
    pdus = _masked_pdus([d for _, _, d in recorded])
    assert f"{len(pdus) + _unicast_pdus(live_path)} PDUs written" in exported.stdout
    if shutil.which("tshark"):
        listing = subprocess.run(["tshark", "-r", str(pcap), "-Y", "dis"], capture_output=True,
                                 text=True, timeout=60)
        assert len(listing.stdout.splitlines()) == len(pdus) + _unicast_pdus(live_path)
    tap = Tap(pairs)
    await Replayer(pcap, ReplayOptions(speed=1000.0, serve=False)).run()
    back = [d for _, _, d in tap.close()]
    assert sorted(_masked(back)) == sorted(pdus + _unicast_list(live_path))


def test_a_write_error_ends_with_a_clear_message_and_a_readable_file(tmp_path: Path) -> None:
    """Under a file size limit (as on a full disk) the sink cuts back to whole chunks."""
    script = f"""
import resource, signal, sys
from pathlib import Path
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
sys.path.insert(0, {str(Path(__file__).parent)!r})
from test_session_file import _header
from dve.client.sessions.record import RecordingError, SessionSink
sink = SessionSink(Path({str(tmp_path / "full.dvr")!r}))
sink.write(sink.encoder.start(_header()))
try:
    for i in range(1000):
        sink.encoder.add(i * 1000, 1, 2, 3, 4, bytes([i % 256]) * 700)
        if i % 3 == 2:
            sink.write(sink.encoder.flush())
except RecordingError as exc:
    print(exc)
"""
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                            timeout=60)
    assert "cannot write" in result.stdout and "File too large" in result.stdout, result
    data = (tmp_path / "full.dvr").read_bytes()
    found = scan(data)
    assert not found.damage and found.records > 0 and found.records % 3 == 0
    assert len(data) <= 20000


def _unicast_records(path: Path) -> list[bytes]:
    data = path.read_bytes()
    out = []
    for offset in scan(data).chunks["offset"].tolist():
        chunk = load_records(data, offset)
        out += [chunk.datagram(i) for i in np.flatnonzero(chunk.flags & FLAG_UNICAST).tolist()]
    return out


def _unicast(path: Path) -> int:
    return len(_unicast_records(path))


def _unicast_list(path: Path) -> list[bytes]:
    return _masked_pdus(_unicast_records(path))


def _unicast_pdus(path: Path) -> int:
    return len(_unicast_list(path))


def _masked_pdus(datagrams: list[bytes]) -> list[bytes]:
    """Every PDU of the datagrams on its own, timestamp zeroed."""
    chunk = chunk_from_datagrams((0, 0, 0, 0, 0, d, 0) for d in datagrams)
    pdus = index_pdus(chunk)
    payload = chunk.payload.copy()
    payload[(pdus.start[:, None] + np.arange(4, 8)).ravel()] = 0
    return [payload[a:a + n].tobytes() for a, n in zip(pdus.start.tolist(),
                                                       pdus.length.tolist(), strict=True)]


# ---------------------------------------------------------------- the Replayer's controls


def _synthetic(path: Path, seconds: float = 2.0, entities: int = 4, hz: float = 50.0,
               extra: bytes | None = None) -> None:
    """A session of ``entities`` moving along x at 1 m/s, one datagram per tick (plus, if
    given, a foreign datagram at 0.5 s)."""
    from dve.protocol.batch import EntityStateBatch, encode_entity_states
    from dve.protocol.session_file import SessionEncoder, SessionHeader, StartState, ipv4_int

    sys.path.insert(0, str(Path(__file__).parent))
    from test_session_file import PLAN

    batch = EntityStateBatch.zeros(entities)
    batch.entity_id[:] = np.column_stack([np.ones(entities), np.ones(entities),
                                          np.arange(1, entities + 1)])
    start = StartState(100.0, {0: 0}, np.zeros((0, 5), np.int64), encode_entity_states(batch))
    encoder = SessionEncoder()
    out = bytearray(encoder.start(SessionHeader(exercise=1, group_plan=PLAN, world_hash="",
                                                start_time_ns=time.time_ns(),
                                                start_state=start)))
    group, src = ipv4_int("239.255.1.7"), ipv4_int("127.0.0.1")
    for tick in range(int(seconds * hz)):
        batch.location[:, 0] = tick / hz
        batch.timestamp[:] = 12345 << 1
        encoder.add(round(tick / hz * 1e9), src, 3000, group, 3000,
                    encode_entity_states(batch))
        if extra is not None and tick == int(hz / 2):
            encoder.add(round(tick / hz * 1e9) + 1, src, 3000, group, 3000, extra)
        if tick % 25 == 24:
            out += encoder.flush()
    out += encoder.close()
    path.write_bytes(bytes(out))


class _Sink:
    """A local UDP socket the replay sends to (--to 127.0.0.1:PORT)."""

    def __init__(self) -> None:
        import socket

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()

    def take(self) -> list[bytes]:
        out = []
        with contextlib.suppress(BlockingIOError):
            while True:
                out.append(self.sock.recv(65535))
        return out


def _options(sink: _Sink, **kw) -> ReplayOptions:
    return ReplayOptions(serve=False, destination=sink.address, **kw)


async def test_pause_seek_speed_and_position(tmp_path: Path) -> None:
    path = tmp_path / "s.dvr"
    _synthetic(path, seconds=2.0)
    sink = _Sink()
    replayer = Replayer(path, _options(sink, speed=2.0))
    assert replayer.duration == pytest.approx(1.98) and replayer.speed == 2.0
    task = asyncio.create_task(replayer.run())
    await asyncio.sleep(0.2)
    replayer.pause()
    frozen = replayer.position
    await asyncio.sleep(0.3)
    assert replayer.paused and replayer.position == frozen and 0.25 < frozen < 0.7
    sent = replayer.stats.records
    await asyncio.sleep(0.1)
    assert replayer.stats.records == sent
    replayer.seek(1.5)  # ahead: what lies between is skipped, not sent
    replayer.resume()
    replayer.set_speed(4.0)
    began = time.monotonic()
    stats = await task
    assert time.monotonic() - began < 0.5
    received = sink.take()
    assert stats.records == len(received) < 100
    firsts = [float(np.frombuffer(d[48:56], ">f8")[0]) for d in received]
    assert max(np.diff(firsts)) > 0.8  # the jump from ~0.5 to 1.5 s
    assert firsts[-1] == pytest.approx(1.98)


async def test_loop_window_exercise_and_timestamps(tmp_path: Path) -> None:
    path = tmp_path / "s.dvr"
    foreign = b"\x07\x01\xc8\x63\x00\x00\x00\x00\x00\x10\x00\x00" + b"WXYZ"  # type 200
    _synthetic(path, seconds=2.0, extra=foreign)
    sink = _Sink()
    stats = await Replayer(path, _options(sink, speed=math.inf, start=0.4, end=0.8,
                                          exercise=42)).run()
    got = sink.take()
    assert stats.records == len(got) == 21 + 1  # 0.40 .. 0.80 s at 50 Hz, and the foreign one
    unknown = [d for d in got if d[2] == 200]
    assert unknown[0][12:] == b"WXYZ" and unknown[0][1] == 42
    states = [d for d in got if d[2] == 1]
    assert {d[1] for d in states} == {42}
    assert np.frombuffer(states[0][48:56], ">f8")[0] == pytest.approx(0.4)
    now_units = int((time.time() % 3600.0) / (3600.0 / 2**31))
    stamp = int.from_bytes(states[0][4:8], "big")
    assert stamp & 1 == 0 and abs((stamp >> 1) - now_units) < 2**31 / 3600 * 2  # < 2 s


async def test_loop_replays_the_window_again_until_stopped(tmp_path: Path) -> None:
    path = tmp_path / "s.dvr"
    _synthetic(path, seconds=0.5)
    sink = _Sink()
    replayer = Replayer(path, _options(sink, speed=4.0, loop=True))
    task = asyncio.create_task(replayer.run())
    await asyncio.sleep(0.45)  # a pass takes ~0.12 s
    replayer.stop()
    stats = await task
    assert stats.loops >= 2 and stats.records == len(sink.take()) >= 3 * 25


def test_entity_states_at_a_time_and_the_time_parsers(tmp_path: Path) -> None:
    from dve.client.sessions.replay_cli import is_destination, parse_speed, parse_time
    from dve.client.sessions.replay_sources import ReplayError

    path = tmp_path / "s.dvr"
    _synthetic(path, seconds=2.0)
    replayer = Replayer(path, ReplayOptions(serve=False))
    assert replayer.entity_states_at(0.0).location[:, 0].tolist() == [0.0] * 4
    assert replayer.entity_states_at(1.0).location[:, 0].tolist() == [1.0] * 4
    assert replayer.entity_states_at(-1).location[:, 0].tolist() == [0.0] * 4  # start state
    start = 1_765_650_000.0  # 2025-12-13T18:20:00Z
    assert parse_time("12.5", start) == 12.5
    assert parse_time("18:20:30", start) == 30.0
    assert parse_time("2025-12-13T18:21:00Z", start) == 60.0
    assert parse_speed("max") == math.inf and parse_speed("10x") == 10.0
    assert is_destination("127.0.0.1:4000") and not is_destination("10:30:00")
    with pytest.raises(ReplayError):
        parse_time("yesterday", start)
    with pytest.raises(ReplayError):
        ReplayOptions(speed=5000.0)


@pytest.mark.netns
async def test_observers_join_a_replay_and_rejoin_after_seeks(netns, tmp_path: Path
                                                                    ) -> None:
    path = tmp_path / "s.dvr"
    _synthetic(path, seconds=4.0, entities=3, hz=20.0)
    replayer = Replayer(path, ReplayOptions(speed=1.0))
    task = asyncio.create_task(replayer.run())
    await asyncio.sleep(1.5)
    config = ClientConfig(name="late", join_timeout=5.0, snapshot_timeout=5.0)
    async with Client(config) as late:
        # the snapshot holds the entities as replayed so far, not as recorded at the start
        first = late.frame()
        assert len(first) == 3 and 1.2 < first.position[:, 0].min() < 2.5
        replayer.seek(0.2)
        deadline = time.monotonic() + 5.0
        while late.stats.rejoins == 0 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        assert late.stats.rejoins == 1 and late.failure is None
        assert late.frame().position[:, 0].max() < 1.5
        replayer.seek(3.0)  # ahead: rejoin too, and see the world as it is there
        deadline = time.monotonic() + 5.0
        while late.stats.rejoins == 1 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        assert late.stats.rejoins == 2 and late.frame().position[:, 0].min() > 2.9
    replayer.stop()
    await task
    assert replayer.stats.late_joins == 3


def test_cells_and_region_pick_their_grid_groups() -> None:
    from dve.client.sessions.record import RecordingError
    from dve.protocol.extension import GroupPlan

    plan = GroupPlan(25.0, "239.255.1.0/24", 256, 3000)
    everything = selected_groups(plan, ClientConfig(), (), None)
    assert len(everything) == 1 + 256 + 256 and everything[0] == ("239.255.0.1", 3000)
    region = selected_groups(plan, ClientConfig(), (), (0.0, 0.0, 49.0, 20.0))  # 2 x 1 cells
    cells = selected_groups(plan, ClientConfig(), ((0, 0), (1, 0)), None)
    assert region == cells and len(region) == 1 + 2 + 256
    with pytest.raises(RecordingError):
        selected_groups(plan, ClientConfig(), (), (10.0, 0.0, 0.0, 5.0))


def test_inspect_summary_plot_and_jsonl_export(tmp_path: Path) -> None:
    import json

    from dve.client.sessions.inspect import export_jsonl, plot, summarise

    path = tmp_path / "s.dvr"
    foreign = b"\x07\x01\xc8\x63\x00\x00\x00\x00\x00\x10\x00\x00" + b"WXYZ"
    _synthetic(path, seconds=1.0, entities=4, hz=20.0, extra=foreign)
    summary = summarise(path, tracks=True)
    assert summary.records == 21 and summary.pdus == 20 * 4 + 1
    assert summary.by_type["EntityState"] == 80 and summary.by_type["unknown type 200"] == 1
    assert summary.entities == 4 and summary.start_entities == 4 and not summary.gaps
    assert summary.known_per_s.tolist() == [4.0]
    assert len(summary.tracks) == 4 and "duration 0.950 s" in "\n".join(summary.lines())
    plot(summary, tmp_path / "s.png")
    assert (tmp_path / "s.png").read_bytes()[:4] == b"\x89PNG"
    assert export_jsonl(path, tmp_path / "s.jsonl") == 81
    lines = [json.loads(line) for line in (tmp_path / "s.jsonl").read_text().splitlines()]
    assert lines[0]["pdu"] == "EntityState" and lines[0]["dst"] == "239.255.1.7:3000"
    assert not [line for line in lines if "error" in line]  # an unknown type is no error
    odd = [line for line in lines if line["pdu"] != "EntityState"]
    assert len(odd) == 1 and odd[0]["pdu"] == "unknown type 200"
    assert odd[0]["header"]["protocol_family"] == 99 and odd[0]["body"] == b"WXYZ".hex()


async def test_captures_on_any_port_and_pcapng_replay(tmp_path: Path) -> None:
    from dve.client.sessions.replay_sources import ReplayError
    from dve.protocol.pcap import write_pcap

    states = [bytes([7, 1, 1, 1]) + bytes(4) + (144).to_bytes(2, "big") + bytes(134)
              for _ in range(5)]
    capture = tmp_path / "other.pcap"
    capture.write_bytes(write_pcap([(1000.0 + i * 0.01, d) for i, d in enumerate(states)],
                                   src=("10.1.2.3", 5000), dst=("239.1.2.3", 4000)))
    with pytest.raises(ReplayError, match="port 3000"):
        Replayer(capture, ReplayOptions(serve=False))
    sink = _Sink()
    stats = await Replayer(capture, _options(sink, port=4000, speed=math.inf)).run()
    assert stats.records == 5 and len(sink.take()) == 5
    if shutil.which("editcap"):
        pcapng = tmp_path / "other.pcapng"
        subprocess.run(["editcap", "-F", "pcapng", str(capture), str(pcapng)], check=True,
                       capture_output=True, timeout=30)
        replayer = Replayer(pcapng, _options(sink, port=4000, speed=math.inf))
        assert replayer.duration == pytest.approx(0.04)
        assert (await replayer.run()).records == 5 and len(sink.take()) == 5


async def test_hold_at_end_waits_for_a_seek(tmp_path: Path) -> None:
    path = tmp_path / "s.dvr"
    _synthetic(path, seconds=0.5)
    sink = _Sink()
    replayer = Replayer(path, _options(sink, speed=math.inf, hold_at_end=True))
    task = asyncio.create_task(replayer.run())
    await asyncio.sleep(0.3)
    assert not task.done() and replayer.paused and replayer.position == replayer.duration
    assert replayer.stats.records == 25
    replayer.seek(0.3)
    replayer.resume()
    await asyncio.sleep(0.3)
    replayer.stop()
    stats = await task
    assert stats.records == 25 + 10 == len(sink.take())


def test_a_seek_keeps_a_tracked_avatar_and_its_head(tmp_path: Path) -> None:
    """A tracked avatar's 176-byte Entity States are followed: a seek has the avatar (the
    144-byte rows a viewer scrubs with) and its head (the state's batch)."""
    from test_session_file import _tracked_file

    path = tmp_path / "tracked.dvr"
    path.write_bytes(_tracked_file())
    replayer = Replayer(path, ReplayOptions(serve=False))
    assert replayer.entity_states_at(0.3).entity_id[:, 2].tolist() == [1, 2, 3, 4, 9]
    batch = replayer.state_at(3 * 10**8).entity_states()
    assert batch.has_head.tolist() == [False] * 4 + [True]
    np.testing.assert_allclose(batch.head[4], (0.3, -0.25), atol=1e-6)
    assert batch.location[4, 0] == 3.0
    assert replayer.entity_states_at(0.3).has_head.tolist() == [False] * 4 + [True]


def test_a_replay_late_joiner_gets_a_tracked_avatar_with_its_head(tmp_path: Path) -> None:
    """The stand-in server's late-join answer holds the whole 176-byte PDU of a tracked
    avatar, rewritten like the stream (exercise, timestamps)."""
    from test_session_file import _tracked_file

    from dve.client.sessions.standin_server import snapshot_states
    from dve.protocol.batch import decode_entity_state_block

    path = tmp_path / "tracked.dvr"
    path.write_bytes(_tracked_file())
    replayer = Replayer(path, ReplayOptions(serve=False, exercise=7))
    replayer.state = replayer.state_at(3 * 10**8)
    states, count = snapshot_states(replayer)
    batch = decode_entity_state_block(states)
    assert count == len(batch.entity_id) == 5 and len(states) == 4 * 144 + 176
    assert batch.has_head.tolist() == [False] * 4 + [True]
    np.testing.assert_allclose(batch.head[4], (0.3, -0.25), atol=1e-6)
    assert set(np.frombuffer(states, np.uint8)[[0 * 144 + 1, 4 * 144 + 1]]) == {7}
