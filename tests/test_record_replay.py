"""Record a live `dve server` session with two bots in a private namespace, then: replay it
at 10x and 1x and compare the stream with the file, let an observer late-join the replay
and see the bots where it saw them live, inspect and replay a recorder killed with
SIGKILL, and round-trip the recording through a pcap that tshark reads as DIS."""

from __future__ import annotations

import asyncio
import contextlib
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

from dve.client.bots import Circle, Wander
from dve.client.client import Client
from dve.client.config import ClientConfig
from dve.client.recorder import GroupTap, selected_groups
from dve.client.replayer import Replayer, ReplayOptions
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
from dve.client.recorder import RecordingError, SessionSink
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
