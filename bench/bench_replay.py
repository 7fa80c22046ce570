#!/usr/bin/env python3
"""Record/replay benchmark: timing fidelity at 1x, replay throughput, recording at 100k PDUs/s.

(a) fidelity: a synthetic session (server-like: 30 Hz ticks with ±3 ms jitter, each tick a
    burst of bundled Entity State datagrams) is replayed at 1x by unicast to a local socket
    whose kernel receive timestamps (SO_TIMESTAMPNS) give the replayed inter-arrival times;
    the metric is |replayed − recorded| inter-arrival, p50 and p99, over every datagram.
(b) throughput: a 10-minute, 1,000-entity session (5 Entity State PDUs per entity per
    second, 9 per datagram, synthesised with the session writer) replayed at ``max`` to
    its multicast groups (nobody listening); PDUs per second including reading the file.
    Peer: a bare ``sendto`` loop over the same datagrams already in memory (no file, no
    scheduling, no rewriting) in the same run, the ceiling of Python's send path.
(c) recording: ``dve record`` (a real subprocess) joins a replay of a 100,000 PDUs/s
    session (the replayer serves Join and the snapshot like a server) and records it;
    loss = 1 − recorded multicast datagrams / datagrams sent.

The 1x fidelity is measured twice: at normal priority (at the mercy of whatever else the
machine runs) and with SCHED_FIFO real-time priority (``dve replay --realtime``), which is
how a replay that must keep time is run; the target is checked on the latter.

Multicast stays on 127.0.0.1 with TTL 0 (port 3900, away from a live server's 3000).
Usage: ``python bench/bench_replay.py [--quick] [--json PATH]``
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import multiprocessing
import os
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from dve.client.sessions.replay_cli import ReplayOptions
from dve.client.sessions.replay_schedule import Replayer
from dve.protocol.batch import ESPDU_SIZE, EntityStateBatch, encode_entity_states
from dve.protocol.extension import GroupPlan
from dve.protocol.session_file import (
    FLAG_UNICAST,
    RecordChunk,
    SessionEncoder,
    SessionHeader,
    StartState,
    ipv4_int,
    load_records,
    scan,
)
from dve.protocol.transport import MulticastConfig, free_port, open_send_socket

PORT = 3900
TICK_HZ = 30
PER_DATAGRAM = 9


def synthesize(path: Path, entities: int, seconds: float, rate_hz: float = 5.0,
               jitter_s: float = 0.003, seed: int = 1, show: bool = True) -> int:
    """Write a session of ``entities`` moving entities; returns the datagram count."""
    rng = np.random.default_rng(seed)
    batch = EntityStateBatch.zeros(entities)
    number = np.arange(entities)
    batch.entity_id[:] = np.column_stack([np.ones(entities), np.ones(entities),
                                          number % 65535 + 1])
    origin = rng.uniform(-200, 200, (entities, 3))
    origin[:, 2] = 0.9
    velocity = rng.uniform(-2, 2, (entities, 3)).astype(np.float32)
    velocity[:, 2] = 0
    batch.linear_velocity[:] = velocity
    batch.location[:] = origin
    start = StartState(0.0, {0: 0}, np.zeros((0, 5), np.int64), encode_entity_states(batch))
    header = SessionHeader(exercise=1, group_plan=GroupPlan(25.0, "239.255.1.0/24", 256, PORT),
                           world_hash="", start_time_ns=time.time_ns(), session_port=PORT,
                           start_state=start, source="synthetic")
    encoder = SessionEncoder()
    period = max(1, round(TICK_HZ / rate_hz))
    ticks = int(seconds * TICK_HZ)
    per_chunk = TICK_HZ // 2
    group_base = ipv4_int("239.255.1.0")
    src = ipv4_int("127.0.0.1")
    total = 0
    with open(path, "wb") as out:
        out.write(encoder.start(header))
        for first in range(0, ticks, per_chunk):
            tick = np.arange(first, min(first + per_chunk, ticks))
            rows = [np.flatnonzero(number % period == k % period) for k in tick.tolist()]
            counts = np.array([len(r) for r in rows])
            picked = np.concatenate(rows)
            when = np.repeat(tick / TICK_HZ, counts)
            batch.location[picked] = origin[picked] + velocity[picked] * when[:, None]
            block = encode_entity_states(batch.take(picked))
            # datagrams of up to 9 PDUs per tick
            per_tick = -(-counts // PER_DATAGRAM)
            lengths = np.concatenate([np.minimum(PER_DATAGRAM, c - PER_DATAGRAM *
                                                 np.arange(d)) for c, d in
                                      zip(counts, per_tick, strict=True)]) * ESPDU_SIZE
            tick_of = np.repeat(tick, per_tick)
            within = np.concatenate([np.arange(d) for d in per_tick])
            base_ns = (tick_of * 1e9 / TICK_HZ + rng.uniform(0, jitter_s, len(tick_of))
                       .repeat(1) * 1e9).astype(np.int64)
            t = base_ns + within * 4000  # a burst: a few microseconds apart
            n = len(t)
            chunk = RecordChunk(
                time_ns=t.astype(np.uint64), src_addr=np.full(n, src, np.uint32),
                dst_addr=(group_base + within % 16).astype(np.uint32),
                src_port=np.full(n, 40000, np.uint16), dst_port=np.full(n, PORT, np.uint16),
                length=lengths.astype(np.uint16), flags=np.zeros(n, np.uint8),
                payload=np.frombuffer(block, np.uint8))
            out.write(encoder.chunk(chunk))
            total += n
            if show and first % (per_chunk * 120) == 0:
                print(f"  synthesising {path.name}: {first / TICK_HZ:6.0f} / {seconds:.0f} s",
                      flush=True)
        out.write(encoder.close())
    return total


def _receive(rx: socket.socket, out) -> None:
    """Kernel receive times of every datagram until 2 s of silence (a child process, so
    the receiver never competes with the replayer for the interpreter lock)."""
    stamps: list[int] = []
    while True:
        try:
            _, ancillary, _, _ = rx.recvmsg(65535, 64)
        except TimeoutError:
            break
        for _level, _kind, value in ancillary:
            seconds, nanos = struct.unpack("=qq", value[:16])
            stamps.append(seconds * 1_000_000_000 + nanos)
    out.send(stamps)


def fidelity(path: Path) -> tuple[float, float, int]:
    """p50/p99 |replayed − recorded| inter-arrival (ms) at 1x, and datagrams compared."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
    rx.setsockopt(socket.SOL_SOCKET, 35, 1)  # SO_TIMESTAMPNS
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    context = multiprocessing.get_context("fork")
    parent, child = context.Pipe()
    receiver = context.Process(target=_receive, args=(rx, child), daemon=True)
    receiver.start()
    options = ReplayOptions(speed=1.0, serve=False, destination=rx.getsockname())
    asyncio.run(Replayer(path, options).run())
    stamps = parent.recv()
    receiver.join()
    rx.close()
    data = path.read_bytes()
    recorded = np.concatenate([load_records(data, o).time_ns.astype(np.int64)
                               for o in scan(data).chunks["offset"].tolist()])
    n = min(len(recorded), len(stamps))
    error = np.abs(np.diff(np.array(stamps[:n])) - np.diff(np.sort(recorded)[:n])) / 1e6
    return float(np.percentile(error, 50)), float(np.percentile(error, 99)), n


def throughput(path: Path) -> tuple[float, int, float]:
    """Replay at max to the recorded groups; (PDUs/s, PDUs, peer PDUs/s)."""
    stats = asyncio.run(Replayer(path, ReplayOptions(speed=math.inf, serve=False)).run())
    # the peer: bare sendto of the same datagrams from memory (first 200k datagrams)
    data = path.read_bytes()
    found = scan(data)
    datagrams, groups = [], []
    for offset in found.chunks["offset"].tolist():
        chunk = load_records(data, offset)
        starts = chunk.starts.tolist()
        datagrams += [bytes(chunk.payload[a:a + n]) for a, n in
                      zip(starts, chunk.length.tolist(), strict=True)]
        groups += [socket.inet_ntoa(int(g).to_bytes(4, "big")) for g in chunk.dst_addr.tolist()]
        if len(datagrams) > 200_000:
            break
    sock = open_send_socket(MulticastConfig(port=PORT))
    sock.setblocking(True)
    pdus = sum(len(d) // ESPDU_SIZE for d in datagrams)
    began = time.perf_counter()
    for datagram, group in zip(datagrams, groups, strict=True):
        sock.sendto(datagram, (group, PORT))
    peer = pdus / (time.perf_counter() - began)
    sock.close()
    return stats.pdus_per_second, stats.pdus, peer


async def _record_replay(path: Path, out: Path, seconds: float
                         ) -> tuple[int, int, int, float]:
    control, snapshot = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    replayer = Replayer(path, ReplayOptions(speed=1.0, control_port=control,
                                            snapshot_port=snapshot))
    replayer.pause()
    task = asyncio.create_task(replayer.run())
    recorder = subprocess.Popen(
        [sys.executable, "-m", "dve", "record", "-o", str(out), "--server",
         f"127.0.0.1:{control}", "--port", str(PORT), "--duration", str(seconds + 30)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    deadline = time.monotonic() + 30
    while not (out.exists() and out.stat().st_size > 64) and time.monotonic() < deadline:
        await asyncio.sleep(0.1)
    await asyncio.sleep(0.5)
    replayer.resume()
    stats = await task
    await asyncio.sleep(1.0)
    recorder.send_signal(signal.SIGTERM)
    output = recorder.communicate(timeout=30)[0].decode()
    print("  " + output.strip().replace("\n", "\n  "))
    data = out.read_bytes()
    recorded = 0
    for offset in scan(data).chunks["offset"].tolist():
        chunk = load_records(data, offset)
        recorded += int(((chunk.flags & FLAG_UNICAST) == 0).sum())
    drops = int(output.rsplit("kernel drops ", 1)[-1].split(")")[0].split(";")[0]) \
        if "kernel drops" in output else -1
    return stats.records, recorded, drops, stats.pdus / seconds  # a 1x replay of `seconds`


def _realtime(on: bool) -> bool:
    """SCHED_FIFO for this process (as `dve replay --realtime` does), or back to normal;
    False where the system refuses (not root)."""
    try:
        if on:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        return False
    return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, runs in seconds")
    parser.add_argument("--json", type=Path, help="write the results here")
    args = parser.parse_args()
    big_entities, big_seconds = (1000, 30.0) if args.quick else (1000, 600.0)
    fidelity_s = 5.0 if args.quick else 20.0
    record_s = 3.0 if args.quick else 10.0
    metrics: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as folder:
        work = Path(folder)
        print(f"(a) timing fidelity at 1x, {fidelity_s:g} s of 200 entities", flush=True)
        small = work / "fidelity.dvr"
        synthesize(small, 200, fidelity_s, show=False)
        p50, p99, n = fidelity(small)
        metrics.update(timing_error_p50_ms_normal_priority=p50,
                       timing_error_p99_ms_normal_priority=p99)
        realtime = _realtime(True)
        p50, p99, n = fidelity(small)
        _realtime(False)
        metrics.update(timing_error_p50_ms=p50, timing_error_p99_ms=p99,
                       timing_datagrams=float(n), timing_realtime_priority=float(realtime))
        print(f"(b) throughput: {big_seconds:g} s of {big_entities} entities", flush=True)
        big = work / "big.dvr"
        datagrams = synthesize(big, big_entities, big_seconds)
        rate, pdus, peer = throughput(big)
        metrics.update(replay_pdus_per_s=rate, replay_pdus=float(pdus),
                       session_seconds=big_seconds, session_entities=float(big_entities),
                       session_bytes=float(big.stat().st_size),
                       session_datagrams=float(datagrams), peer_sendto_pdus_per_s=peer,
                       replay_vs_bare_sendto=rate / peer)
        big.unlink()
        print(f"(c) recording a 100,000 PDUs/s replay for {record_s:g} s", flush=True)
        fast = work / "fast.dvr"
        synthesize(fast, 20000, record_s, show=False)
        sent, recorded, drops, offered = asyncio.run(
            _record_replay(fast, work / "rec.dvr", record_s))
        metrics.update(record_sent_datagrams=float(sent),
                       record_recorded_datagrams=float(recorded),
                       record_kernel_drops=float(drops), record_offered_pdus_per_s=offered,
                       record_loss_fraction=1.0 - recorded / max(1, sent))
    targets = {
        "timing_error_p99_ms": {"value": metrics["timing_error_p99_ms"], "op": "<=",
                                "target": 1.0},
        "replay_pdus_per_s": {"value": metrics["replay_pdus_per_s"], "op": ">=",
                              "target": 500_000},
        "record_loss_fraction": {"value": metrics["record_loss_fraction"], "op": "<=",
                                 "target": 0.0},
    }
    print(f"\n{'metric':32s} {'value':>16s}")
    for name, value in metrics.items():
        print(f"{name:32s} {value:16,.4f}")
    print(f"\n{'target':28s} {'value':>14s} {'op':>3s} {'target':>12s}  ok")
    for name, t in targets.items():
        ok = t["value"] <= t["target"] if t["op"] == "<=" else t["value"] >= t["target"]
        print(f"{name:28s} {t['value']:14,.4f} {t['op']:>3s} {t['target']:12,.4f}  "
              f"{'yes' if ok else 'NO'}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"benchmark": "replay", "metrics": metrics,
                                         "targets": targets}, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
