"""Nack answers are budgeted (issue #24, item 5): merged ranges, a byte budget per session
and for the server, Gone for a gap too large to resend, answers only to the session's own
address; and against the real server, a Nack flood's amplification stays bounded."""

from __future__ import annotations

import asyncio
import itertools
import time
import urllib.request

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.protocol.codec import decode_datagram
from dve.protocol.extension import GonePdu, NackPdu
from dve.protocol.pdus import CreateEntityPdu, RemoveEntityPdu, SignalPdu
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.reliability import MAX_RESEND_PER_NACK, EventChannel, merged_ranges

from test_server_support import TestClient, run_server

sequences = st.integers(-5, 80)
range_lists = st.lists(st.tuples(sequences, sequences), max_size=40)


def _channel(n: int, window: int = 64, size: int = 0) -> tuple[EventChannel, list[bytes]]:
    channel = EventChannel(0, window=window, exercise=1)
    sent = [channel.emit(RemoveEntityPdu(request_id=i) if not size else
                         SignalPdu(data=bytes(size)))
            for i in range(n)]
    return channel, sent


@given(range_lists, st.integers(1, 60), st.integers(1, 60))
def test_merged_ranges_cover_each_asked_sequence_once(ranges, low, span) -> None:
    high = low + span
    merged = merged_ranges(ranges, low, high)
    covered = [s for a, b in merged for s in range(a, b + 1)]
    asked = {s for a, b in ranges for s in range(max(a, low), min(b, high) + 1)}
    assert covered == sorted(asked)  # sorted, no duplicates, nothing outside low..high
    assert all(b + 1 < a2 for (_, b), (a2, _) in itertools.pairwise(merged))


@settings(max_examples=200)
@given(range_lists, st.floats(0, 20_000))
def test_an_answer_is_distinct_kept_events_within_the_budget(ranges, budget) -> None:
    channel, sent = _channel(70, window=64)  # sequences 7..70 are kept
    answer = channel.answer(ranges, budget)
    asked = sorted({s for a, b in ranges for s in range(max(a, 1), min(b, 70) + 1)})
    if asked and asked[0] < channel.first_available:
        assert answer.datagrams == [] and answer.gone.first_available == 7
        return
    expected = [sent[s - 1] for s in asked]
    assert answer.datagrams == expected[:len(answer.datagrams)]  # oldest first, each once
    assert sum(map(len, answer.datagrams)) <= budget
    assert len(answer.datagrams) + answer.deferred == len(expected)
    if sum(map(len, expected)) <= budget:
        assert answer.deferred == 0 and answer.gone is None


def test_overlapping_ranges_resend_each_event_once() -> None:
    channel, sent = _channel(40)
    answer = channel.answer([(1, 40)] * 256)
    assert answer.datagrams == sent and answer.gone is None


def test_a_gap_beyond_one_burst_gets_gone_past_the_gap() -> None:
    channel, sent = _channel(40, size=1000)
    answer = channel.answer([(5, 30)], budget=1e9, burst=10_000)
    assert answer.refused and answer.datagrams == []
    assert answer.gone.first_available == 31  # the client re-syncs (its gap starts below)
    small = channel.answer([(5, 7)], budget=1e9, burst=10_000)
    assert small.datagrams == sent[4:7] and not small.refused


def test_one_answer_resends_at_most_max_resend_per_nack() -> None:
    channel, _ = _channel(1000, window=1000)
    answer = channel.answer([(1, 1000)])
    assert len(answer.datagrams) == MAX_RESEND_PER_NACK
    assert answer.deferred == 1000 - MAX_RESEND_PER_NACK


# --------------------------------------------------------------------------- the server


@pytest.fixture(scope="module")
def world_source():
    return load_server_world(None)


def _server(world_source, **changes) -> Server:
    loaded, world_hash = load_server_world(None)
    return Server(ServerSettings(**changes), loaded, world_hash)


def _answers(server: Server) -> list[tuple[tuple[str, int], bytes]]:
    outbox = server.take_pending()
    return [(address, d) for address, datagrams in outbox.unicast for d in datagrams]


def _big_events(server: Server, n: int, size: int) -> None:
    for _ in range(n):
        server.emit(SignalPdu(data=bytes(size)))
    server.take_pending()


def test_a_nack_flood_gets_at_most_the_budget(world_source) -> None:
    server = _server(world_source, recovery_bytes_per_s=20_000.0)
    welcome = server.clients.join(1, "flood", ("127.0.0.1", 7), False, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    _big_events(server, 16, 1000)  # 16 kB: fits in one burst
    nack = NackPdu(channel=0, ranges=((1, 16),) * 256)
    sent = 0
    for i in range(200):  # 2 s at 100 Nacks/s
        server.clients.nack(session, nack, 10.0 + i / 100)
        answers = _answers(server)
        assert {address for address, _ in answers} <= {session.address}
        sent += sum(len(d) for _, d in answers)
    assert sent <= 20_000 * 3  # one burst plus two seconds' refill
    assert sent >= 20_000  # a real client is still answered
    assert server.metrics.totals["rejects"] == 0


def test_answers_go_to_the_session_address_and_budgets_are_per_session(world_source) -> None:
    server = _server(world_source, recovery_bytes_per_s=20_000.0,
                     recovery_total_bytes_per_s=50_000.0)
    sessions = [server.sessions.get(server.clients.join(i, f"c{i}", ("127.0.0.1", 100 + i), False,
                                                True, 0.0).session_token) for i in range(4)]
    _big_events(server, 16, 1000)
    nack = NackPdu(channel=0, ranges=((1, 16),))
    got = []
    for session in sessions:
        server.clients.nack(session, nack, 5.0)
        answers = _answers(server)
        assert {address for address, _ in answers} <= {session.address}
        got.append(sum(len(d) for _, d in answers))
    first = got[0]
    assert got[1] == first > 15_000  # another session's Nacks cost this one nothing
    assert sum(got) <= 50_000  # the server's budget caps all sessions together
    assert got[3] < first


def test_gone_when_the_gap_exceeds_one_burst(world_source) -> None:
    server = _server(world_source, recovery_bytes_per_s=5_000.0)
    session = server.sessions.get(server.clients.join(1, "c", ("127.0.0.1", 9), False, True,
                                              0.0).session_token)
    _big_events(server, 20, 1000)
    server.clients.nack(session, NackPdu(channel=0, ranges=((1, 20),)), 1.0)
    (answer,) = [p for _, d in _answers(server) for p in decode_datagram(d)]
    assert isinstance(answer, GonePdu) and answer.first_available == 21
    assert server.metrics.registry.get_sample_value("dve_recovery_refused_total") == 1


# --------------------------------------------------------------------------- real server

#: Chat lines of this many bytes: large events make the amplification visible.
CHAT_BYTES = 3000
CHATS = 50
AMPLIFICATION_BOUND = 20.0


def _metric(name: str) -> float:
    text = urllib.request.urlopen("http://127.0.0.1:9300/metrics", timeout=5).read().decode()
    return sum(float(line.split()[-1]) for line in text.splitlines()
               if line.startswith(name + " ") or line.startswith(name + "{"))


async def _chat(client: TestClient, n: int) -> None:
    avatar = client.welcome.avatar
    for _ in range(n):
        await client.send(SignalPdu(entity_id=avatar, encoding_scheme=0x4000,
                                    data=bytes(CHAT_BYTES)))
        await asyncio.sleep(0.01)


@pytest.mark.netns
async def test_a_nack_flood_is_not_amplified_and_recovery_still_works(netns) -> None:
    with run_server(netns, "--tick-hz", "30", "--metrics-port", "9300"):
        async with TestClient.connect("talker") as talker, \
                TestClient.connect("flood") as flood:
            await talker.join()
            flooding = await flood.join()
            await talker.wait_for(lambda: any(tuple(c.receiving_id) == tuple(flooding.avatar)
                                              for c in talker.of_type(CreateEntityPdu)),
                                  what="the flood client's Create Entity")
            # the talker loses six of its chat events on the group (the later ones show the gap)
            base = talker.last_event
            talker.drop(range(base + CHATS - 10, base + CHATS - 4))
            await _chat(talker, CHATS)
            await flood.wait_for(lambda: flood.last_event >= base + CHATS,
                                 what="the chat events")
            last = flood.last_event
            # 20 Nacks of ~2 kB at once (the 50 MB), then 100 per second for 2 s:
            # 256 overlapping ranges, each over every event
            nack = NackPdu(channel=0, ranges=((1, last),) * 256)
            size = len(nack.encode()) + 60  # plus the AuthTrailer
            out0 = await asyncio.to_thread(_metric, "dve_bytes_out_total")
            started = time.monotonic()
            for _ in range(20):
                await flood.send(nack)
            for _ in range(200):
                await flood.send(nack)
                await asyncio.sleep(0.01)
            elapsed = time.monotonic() - started
            await asyncio.sleep(0.5)
            out = await asyncio.to_thread(_metric, "dve_bytes_out_total") - out0
            # a client that really lost events still gets them back
            assert talker.missing(last)
            await talker.recover(last)
            assert not talker.missing(last)
    flood_in = 220 * size
    print(f"Nack flood: {flood_in} B in, {out:.0f} B out in {elapsed:.1f} s: "
          f"{out / flood_in:.1f}x")
    assert out / flood_in <= AMPLIFICATION_BOUND
    assert out <= 256_000 * (2 + elapsed)  # one burst plus the refill, plus other traffic
