"""The control inbox is fair between sources (issue #24, item 8): one session flooding
intents cannot delay another client's heartbeats."""

from __future__ import annotations

import asyncio
import collections
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.protocol.extension import AvatarControlPdu, HeartbeatPdu
from dve.protocol.fair_queue import INBOX_FULL, SOURCE_FULL, TOO_MANY_SOURCES, FairQueue
from dve.protocol.session.auth import sign

from test_server_support import CONTROL, TestClient, run_server

operations = st.lists(st.one_of(st.tuples(st.just("put"), st.integers(0, 7)),
                                st.just(("pop", 0)),
                                st.tuples(st.just("drain"), st.integers(0, 3))), max_size=300)


@settings(max_examples=300)
@given(operations, st.integers(1, 40), st.integers(1, 12), st.integers(1, 6))
def test_bounded_fifo_per_source_and_nothing_lost_uncounted(ops, limit, per_source,
                                                            max_sources) -> None:
    queue = FairQueue(limit, per_source, max_sources)
    model: dict[int, collections.deque[int]] = collections.defaultdict(collections.deque)
    appended = popped = 0
    for i, (op, source) in enumerate(ops):
        if op == "put":
            queue.append((i.to_bytes(2, "big"), ("10.0.0.1", source)))
            appended += 1
            model[source].append(i)
        elif op == "drain":
            queue.new_drain(source)  # ``source`` is the number of turns here
        elif queue.ready:
            data, (_, source) = queue.popleft()
            popped += 1
            number = int.from_bytes(data, "big")
            while model[source][0] != number:  # what was dropped before it, in order
                model[source].popleft()
            model[source].popleft()
        assert len(queue) <= limit and queue.sources <= max_sources
        assert appended == popped + len(queue) + queue.dropped
        assert all(len(q) <= per_source for q in queue._queues.values())


def test_round_robin_serves_a_quiet_source_behind_a_flood() -> None:
    queue = FairQueue(16384, 512, 2048)
    for i in range(5000):
        queue.append((b"f%d" % i, ("10.0.0.1", 1)))
    queue.append((b"heartbeat", ("10.0.0.2", 2)))
    first = [queue.popleft()[0] for _ in range(2)]
    assert b"heartbeat" in first
    assert queue.drops[SOURCE_FULL] == 5000 - 512  # the flood lost its own oldest


def test_a_drain_gives_each_source_its_turns_and_keeps_the_rest() -> None:
    queue = FairQueue(1000, 500, 10)
    for i in range(100):
        queue.append((b"%d" % i, ("10.0.0.1", 1)))
    queue.append((b"q", ("10.0.0.2", 2)))
    queue.new_drain(16)
    served = []
    while queue.ready:
        served.append(queue.popleft())
    assert [s for _, (_, s) in served].count(1) == 16 and (b"q", ("10.0.0.2", 2)) in served
    assert len(queue) == 84 and not queue.ready and queue.dropped == 0
    queue.new_drain(16)
    assert queue.popleft() == (b"16", ("10.0.0.1", 1))  # the next drain goes on in order


def test_a_full_inbox_drops_the_heaviest_senders_datagrams() -> None:
    queue = FairQueue(100, 90, 50)
    for i in range(90):
        queue.append((b"%d" % i, ("10.0.0.1", 1)))
    for j in range(40):  # 40 quiet senders, one datagram each
        queue.append((b"q", ("10.0.0.2", 100 + j)))
    assert queue.drops[INBOX_FULL] == 30 and len(queue) == 100
    served = collections.Counter(queue.popleft()[1][1] for _ in range(100))
    assert all(served[100 + j] == 1 for j in range(40))  # no quiet datagram was dropped
    queue.append((b"x", ("10.0.0.3", 1)))
    assert queue.take_drops_by_source() == {("10.0.0.1", 1): 30}


def test_sources_are_bounded() -> None:
    queue = FairQueue(100, 10, 3)
    for port in range(5):
        queue.append((b"x", ("10.0.0.1", port)))
    assert queue.sources == 3 and queue.drops[TOO_MANY_SOURCES] == 2
    queue.popleft()
    queue.append((b"x", ("10.0.0.1", 9)))  # a slot freed: the next new source gets in
    assert queue.sources == 3


# --------------------------------------------------------------------------- real server

#: Twice the issue's 20,000/s: on an idle machine the single FIFO of before sometimes kept
#: up with 20,000/s (p99 70-820 ms over runs), never with 40,000/s (0.4-2 s, lost echoes).
FLOOD_PER_S = 40_000
FLOOD_S = 6.0
#: Round trips are judged over the flood's second half, when a single FIFO has filled.
#: With the fair inbox: p99 24 ms on an idle 2-core machine, 132 ms beside three busy
#: processes (and at 20,000/s up to ~270 ms while other test runs loaded it to load 6).
RTT_P99_BOUND_S = 0.4


#: Sends the datagrams ``head + counter(8 bytes) + tail`` for counters ``first..first+n-1``
#: at ``rate`` per second from a plain socket: a flooder of its own (the test's loop and
#: its clients keep their CPU), pacing itself in batches of 1/100 s.
FLOODER = """
import socket, sys, time
host, port, head, tail, first, n, rate = sys.argv[1:]
head, tail, first, n, rate = bytes.fromhex(head), bytes.fromhex(tail), int(first), int(n), int(rate)
sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
target = (host, int(port))
batch = max(1, rate // 100)
started = time.monotonic()
for i in range(0, n, batch):
    for c in range(first + i, first + min(n, i + batch)):
        sock.sendto(head + c.to_bytes(8, "big") + tail, target)
    time.sleep(max(0.0, started + (i + batch) / rate - time.monotonic()))
print(n / (time.monotonic() - started))
"""


def _flood(client: TestClient, n: int) -> subprocess.Popen[str]:
    """Start flooding ``n`` AvatarControl intents of ``client``'s session at ``FLOOD_PER_S``.

    One datagram is signed with a counter above 2**32 (msgpack writes it as 0xcf and 8
    bytes); the flooder replaces those 8 bytes (no secret: no mac to recompute).
    """
    token = client.welcome.session_token
    body = AvatarControlPdu(entity_id=client.welcome.avatar, velocity=(0.5, 0.0, 0.0),
                            yaw_rate=0.0).encode()
    first = max(client.counter + 1, 2**32)
    template = sign(body, token, first, None)
    at = template.rindex(b"\xcf" + first.to_bytes(8, "big")) + 1
    client.counter = first + n - 1
    return subprocess.Popen(
        [sys.executable, "-c", FLOODER, CONTROL[0], str(CONTROL[1]), template[:at].hex(),
         template[at + 8:].hex(), str(first), str(n), str(FLOOD_PER_S)],
        stdout=subprocess.PIPE, text=True)


async def _round_trips(client: TestClient, flooder: subprocess.Popen[str]
                       ) -> list[tuple[float, float]]:
    """(sent at, round trip) of heartbeats, one every 30 ms while the flooder runs (a
    round trip of 2 s: lost)."""
    rtts = []
    sequence = 1000
    while flooder.poll() is None:
        sequence += 1
        sent = time.monotonic()
        await client.send(HeartbeatPdu(session_token=client.welcome.session_token,
                                       sequence=sequence, sent_time=sent))
        try:
            while (await client.reply(HeartbeatPdu, 2.0)).sequence != sequence:
                pass
            rtts.append((sent, time.monotonic() - sent))
        except TimeoutError:
            rtts.append((sent, 2.0))
        await asyncio.sleep(0.03)
    return rtts


@pytest.mark.netns
async def test_an_intent_flood_does_not_delay_other_heartbeats(netns) -> None:
    with run_server(netns, "--tick-hz", "60") as server:
        async with TestClient.connect("flood", multicast=False) as flood, \
                TestClient.connect("quiet", multicast=False) as quiet:
            await flood.join(multicast=False)
            await quiet.join(wants_avatar=False, multicast=False)
            idle = [(await quiet.heartbeat(i)).sent_time for i in range(1, 3)]
            await flood.heartbeat(1)  # a live session, whose counter the intents follow
            flooder = _flood(flood, int(FLOOD_PER_S * FLOOD_S))
            half_time = time.monotonic() + FLOOD_S / 2
            try:
                samples = await _round_trips(quiet, flooder)
            finally:
                flooder.kill()
                rate = float(flooder.communicate(timeout=5)[0] or 0)
            assert (await quiet.heartbeat(5000)).sequence == 5000
            assert server.process.poll() is None
    rtts = [rtt for sent, rtt in samples if sent >= half_time]
    p50, p99 = (float(x) for x in np.percentile(rtts, [50, 99]))
    print(f"heartbeat RTT in the second half of a {rate:.0f}/s intent flood: "
          f"p50 {p50 * 1e3:.1f} ms, p99 {p99 * 1e3:.1f} ms, {len(rtts)} samples")
    assert idle and len(rtts) >= 10
    assert p99 < RTT_P99_BOUND_S
