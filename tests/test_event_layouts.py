"""Event datagrams in both layouts (dve.protocol.event_datagram): the server's
``[standard PDU][EventSequence]`` and ``[EventSequence][standard PDU]``, which recordings
made before it hold. Every reader (client, late-join state, replay, inspect, export) takes
both."""

from __future__ import annotations

import json
import math
import socket
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_session_file import _header, _states

from dve.client.config import ClientConfig
from dve.client.loadtest.bot import BotRole, LoadBot
from dve.client.receiver import SequencedEvent, parse_datagram
from dve.client.sessions.inspect import export_jsonl, summarise
from dve.client.sessions.replay_cli import ReplayOptions
from dve.client.sessions.replay_schedule import Replayer
from dve.protocol.bundle import unbundle
from dve.protocol.codec import decode
from dve.protocol.event_datagram import event_datagram, is_sequence_tag, tagged_events
from dve.protocol.extension import AuthTrailerPdu, EventSequencePdu
from dve.protocol.pdus import CollisionPdu, CreateEntityPdu, RemoveEntityPdu, StopFreezePdu
from dve.protocol.session_file import SessionEncoder, ipv4_int

#: A Remove Entity of entity 1:1:3 as sequence 4 of channel 0, exercise 3, in the layout
#: recordings made before the standard PDU went first: EventSequence (35 bytes), then the
#: Remove Entity (28 bytes).
OLD_LAYOUT_REMOVE = bytes.fromhex(
    "07039f96000000000023000083a17601a76368616e6e656c00a873657175656e636504"
    "07030c0500000000001c000000010001000000010001000300000007"
)
EVENTS = [CollisionPdu(), CreateEntityPdu(), RemoveEntityPdu(), StopFreezePdu(reason=2)]


def _tag(sequence: int) -> EventSequencePdu:
    return EventSequencePdu(channel=0, sequence=sequence)


def test_the_fixture_holds_the_old_layout() -> None:
    tag, event = (decode(p) for p in unbundle(OLD_LAYOUT_REMOVE))
    assert isinstance(tag, EventSequencePdu) and (tag.channel, tag.sequence) == (0, 4)
    assert isinstance(event, RemoveEntityPdu) and tuple(event.receiving_id) == (1, 1, 3)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(range(len(EVENTS))), st.integers(1, 2**32 - 1)),
                min_size=1, max_size=6), st.booleans())
def test_each_tag_finds_its_event_in_either_layout(events: list[tuple[int, int]],
                                                   old: bool) -> None:
    datagram = b"".join(_tag(s).encode() + EVENTS[k].encode() if old
                        else event_datagram(EVENTS[k].encode(), _tag(s)) for k, s in events)
    parts = unbundle(datagram)
    assert is_sequence_tag(parts[0]) == old  # the standard PDU first, in the server's layout
    found = sorted(tagged_events(parts).items())
    assert [(type(decode(parts[e])), decode(parts[t]).sequence) for e, t in found] == [
        (type(EVENTS[k]), s) for k, s in events]
    assert parse_datagram(datagram).events == [
        SequencedEvent(0, s, decode(EVENTS[k].encode())) for k, s in events]


def _recording(path: Path, event: bytes) -> None:
    """Four entities, the ``event`` datagram on the session group, then the entities again."""
    encoder = SessionEncoder()
    out = bytearray(encoder.start(_header()))
    src, group, session = ipv4_int("127.0.0.1"), ipv4_int("239.255.1.7"), ipv4_int("239.255.0.1")
    encoder.add(0, src, 3000, group, 3000, _states(4))
    encoder.add(10_000_000, src, 3000, session, 3000, event)
    encoder.add(20_000_000, src, 3000, group, 3000, _states(2, x=5.0))
    out += encoder.close()
    path.write_bytes(bytes(out))


def _new_layout_remove() -> bytes:
    tag, event = unbundle(OLD_LAYOUT_REMOVE)
    return bytes(event) + bytes(tag)


LAYOUTS = pytest.mark.parametrize("layout", ["old", "new"])


def _event_bytes(layout: str) -> bytes:
    return OLD_LAYOUT_REMOVE if layout == "old" else _new_layout_remove()


@LAYOUTS
def test_a_recording_in_either_layout_inspects_and_exports(layout: str, tmp_path: Path) -> None:
    path = tmp_path / "s.dvr"
    _recording(path, _event_bytes(layout))
    replayer = Replayer(path, ReplayOptions(serve=False))
    keys = replayer.entity_states_at(1.0).entity_id[:, 2].tolist()
    assert keys == [1, 2, 4]  # the Remove Entity of 3 was followed
    summary = summarise(path, out=lambda _: None)
    assert summary.by_type["RemoveEntity"] == 1 and summary.by_type["EventSequence"] == 1
    assert export_jsonl(path, tmp_path / "s.jsonl", out=lambda _: None) == 4 + 2 + 2
    lines = [json.loads(line) for line in (tmp_path / "s.jsonl").read_text().splitlines()]
    assert not [line for line in lines if "error" in line]


@pytest.mark.netns
@LAYOUTS
async def test_a_recording_in_either_layout_replays_its_events(netns, layout: str,
                                                               tmp_path: Path) -> None:
    """Replayed, the event keeps its layout, a client reads it, and the replay keeps it for
    the Nacks of its observers."""
    path = tmp_path / "s.dvr"
    _recording(path, _event_bytes(layout))
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.settimeout(5.0)
    with sink:
        replayer = Replayer(path, ReplayOptions(serve=False, destination=sink.getsockname(),
                                                speed=math.inf))
        stats = await replayer.run()
        received = [sink.recv(65535) for _ in range(stats.records)]
    (event,) = [d for d in received if any(is_sequence_tag(p) for p in unbundle(d))]
    assert is_sequence_tag(unbundle(event)[0]) == (layout == "old")
    (got,) = parse_datagram(event).events
    assert (got.channel, got.sequence, tuple(got.pdu.receiving_id)) == (0, 4, (1, 1, 3))
    assert set(replayer.events) == {(0, 4)} and replayer.state.channels == {0: 4}
    assert parse_datagram(replayer.events[(0, 4)]).events == [got]


def test_the_load_test_bot_counts_sequences_in_either_layout() -> None:
    """The bot's multicast loss figure (event gaps) reads the tag wherever it is."""
    bot = LoadBot(ClientConfig(), BotRole())
    remove = RemoveEntityPdu().encode()
    for sequence, datagram in ((1, event_datagram(remove, _tag(1))),
                               (2, _tag(2).encode() + remove),
                               (4, event_datagram(remove, _tag(4)) + AuthTrailerPdu(
                                   session_token=b"\0\0\0\1", counter=9, mac=bytes(16)).encode())):
        bot._note_sequence(datagram)
        assert sequence in bot.event_sequences
    assert bot.event_gaps() == (1, 4)  # sequence 3 was never heard
