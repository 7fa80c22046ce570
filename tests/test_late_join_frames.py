"""The late-join snapshot's one typed, versioned format (protocol/session/late_join.py)."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.protocol.frames import FRAME_LENGTH
from dve.protocol.session.late_join import (
    FRAME_ENTITIES,
    LATE_JOIN_VERSION,
    LateJoinAssembler,
    LateJoinFrameError,
    LateJoinHeader,
    late_join_frames,
)

u16 = st.integers(0, 0xFFFF)


def payloads(framed: list[bytes]) -> list[bytes]:
    out = []
    for piece in framed:
        (length,) = FRAME_LENGTH.unpack_from(piece)
        assert len(piece) == FRAME_LENGTH.size + length
        out.append(piece[FRAME_LENGTH.size:])
    return out


@given(st.floats(0, 1e6), st.text(max_size=8),
       st.dictionaries(u16, st.integers(0, 2**31), max_size=3),
       st.lists(st.tuples(u16, u16, u16, u16, u16), max_size=4), st.integers(0, 1100))
def test_frames_round_trip(time: float, world: str, channels: dict[int, int],
                           owners: list[tuple[int, ...]], n: int) -> None:
    header = LateJoinHeader(time, world, channels, n, np.array(owners, np.int64).reshape(-1, 5))
    # 144-byte PDUs: byte 19, the variable parameter count, is 0 (it gives each size)
    states = (bytes(range(19)) + b"\0" + bytes(range(20, 144))) * n
    framed = late_join_frames(header, states)
    assert len(framed) == 2 + -(-n // FRAME_ENTITIES)
    assembler = LateJoinAssembler()
    for payload in payloads(framed):
        assembler.add(payload)
    got, block = assembler.result()
    assert block == states and got.entities == n and got.channels == channels
    assert got.simulation_time == time and got.world_hash == world
    assert got.owners.tolist() == [list(o) for o in owners]
    assert got.version == LATE_JOIN_VERSION


def test_header_bytes_are_the_wire_format_of_version_1() -> None:
    """The map every server, replayer and client exchanged before the format had a home."""
    owners = [[1, 1, 5, 1, 2]]
    old = msgpack.packb({"v": 1, "simulation_time": 2.5, "world_hash": "ab",
                         "channels": {0: 7}, "entities": 3, "owners": owners})
    assert LateJoinHeader(2.5, "ab", {0: 7}, 3, np.array(owners)).encode() == old


@pytest.mark.parametrize("frames", [
    [msgpack.packb({"v": 2})],
    [b"\xc1"],
    [msgpack.packb({"v": 1, "simulation_time": 0, "world_hash": "", "channels": [],
                    "entities": 0})],
    [msgpack.packb({"v": 1, "simulation_time": 0, "world_hash": "", "channels": {},
                    "entities": 2}), b"\x00" * 144, b""],
    [msgpack.packb({"v": 1, "simulation_time": 0, "world_hash": "", "channels": {},
                    "entities": 0}), b"\x00" * 100],
    [msgpack.packb({"v": 1, "simulation_time": 0, "world_hash": "", "channels": {},
                    "entities": 0}), b"", b""],
])
def test_malformed_answers_are_refused(frames: list[bytes]) -> None:
    assembler = LateJoinAssembler()
    with pytest.raises(LateJoinFrameError):
        for payload in frames:
            assembler.add(payload)
        assembler.result()
