"""World snapshots: the late-join stream over TCP (the "world daemon") and on-disk snapshots.

Late join (docs/SESSION_PROTOCOL.md): the client sends one frame holding its session token;
the server answers with a msgpack header frame, frames of back-to-back 144-byte Entity State
PDUs and an empty frame. The frames are built in one synchronous call between two ticks, so
the entity states and the event sequence numbers in the header belong to the same instant.

On disk: ``snapshot-<sim time in ms>.dvesnap`` (msgpack, versioned) written to a temporary
file, fsynced and renamed, so a crash leaves either the old or the new file, never half of
one. ``--restore`` loads the newest readable one.
"""

from __future__ import annotations

import asyncio
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from dve.protocol.batch import encode_entity_states
from dve.protocol.frames import FRAME_LENGTH, frame
from dve.sim import BodyKind, World

from .entities import EntityTable

#: Entity State PDUs per TCP frame.
FRAME_ENTITIES = 512
MAX_REQUEST_FRAME = 256
REQUEST_TIMEOUT_S = 5.0
SNAPSHOT_FORMAT = "dve-server-snapshot"
SNAPSHOT_VERSION = 1
SUFFIX = ".dvesnap"
#: Per-body state a disk snapshot keeps (server-owned bodies of the world file).
_SAVED = ("position", "orientation", "linear_velocity", "angular_velocity", "awake",
          "sleep_time")


class SnapshotError(RuntimeError):
    """A disk snapshot cannot be read or does not fit the world."""



def late_join_frames(table: EntityTable, world_hash: str, channels: dict[int, int]) -> list[bytes]:
    """Every frame of one late-join answer, built at one instant."""
    w = table.world
    rows = np.arange(w.count)
    owned = np.flatnonzero(w.owner >= 0)
    owners = [[table.identity.site, table.identity.application, int(w.id[r]) + 1,
               int(w.owner[r]), 1] for r in owned.tolist()]
    header = msgpack.packb({"v": 1, "simulation_time": float(w.time), "world_hash": world_hash,
                            "channels": channels, "entities": int(w.count), "owners": owners})
    block = encode_entity_states(table.batch(rows, table.current_state(rows)))
    size = FRAME_ENTITIES * 144
    return ([frame(header)] + [frame(block[i:i + size]) for i in range(0, len(block), size)]
            + [frame(b"")])


@dataclass
class LateJoinService:
    """Serves late-join snapshots to clients holding a valid session token."""

    build: Callable[[bytes], list[bytes] | None]  # token -> frames, None for an unknown token
    on_reject: Callable[[str], None]

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            length = FRAME_LENGTH.unpack(await asyncio.wait_for(reader.readexactly(4),
                                                          REQUEST_TIMEOUT_S))[0]
            if length > MAX_REQUEST_FRAME:
                self.on_reject("snapshot_bad_request")
                return
            token = await asyncio.wait_for(reader.readexactly(length), REQUEST_TIMEOUT_S)
            frames = self.build(token)
            if frames is None:
                self.on_reject("snapshot_unknown_token")
                return
            writer.writelines(frames)
            await asyncio.wait_for(writer.drain(), REQUEST_TIMEOUT_S)
        except (TimeoutError, asyncio.IncompleteReadError, ConnectionError):
            self.on_reject("snapshot_connection")
        finally:
            writer.close()


# --------------------------------------------------------------------------- disk


def disk_snapshot(world: World, world_hash: str, sequences: dict[int, int]) -> bytes:
    """The bytes of an on-disk snapshot of the server-owned (non-avatar) bodies."""
    rows = np.flatnonzero((world.owner < 0) & (world.kind != BodyKind.STATIC))
    body: dict[str, Any] = {
        "format": SNAPSHOT_FORMAT,
        "version": SNAPSHOT_VERSION,
        "world_hash": world_hash,
        "time": float(world.time),
        "sequences": {int(k): int(v) for k, v in sequences.items()},
        "id": world.id[rows].tolist(),
    }
    for name in _SAVED:
        column = getattr(world, name)[rows]
        body[name] = [column.dtype.str, list(column.shape), column.tobytes()]
    return msgpack.packb(body, use_bin_type=True)


def write_atomic(folder: Path, name: str, data: bytes, keep: int) -> Path:
    """Write ``data`` as ``folder/name`` atomically; keep the newest ``keep`` snapshots."""
    folder.mkdir(parents=True, exist_ok=True)
    final = folder / name
    temp = folder / f".{name}.tmp"
    with open(temp, "wb") as handle:
        handle.write(data)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temp, final)
    directory = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)
    for old in snapshot_files(folder)[keep:]:
        old.unlink(missing_ok=True)
    return final


def snapshot_name(world: World) -> str:
    return f"snapshot-{round(world.time * 1000):015d}{SUFFIX}"


def snapshot_files(folder: Path) -> list[Path]:
    """Snapshots in ``folder``, newest first."""
    return sorted(folder.glob(f"snapshot-*{SUFFIX}"), reverse=True)


@dataclass(frozen=True)
class Restored:
    path: Path
    time: float
    sequences: dict[int, int]
    bodies: int


def read_snapshot(path: Path) -> dict[str, Any]:
    try:
        body = msgpack.unpackb(path.read_bytes(), raw=False, strict_map_key=False)
    except (OSError, ValueError, msgpack.ExtraData, msgpack.FormatError,
            msgpack.StackError) as exc:
        raise SnapshotError(f"{path}: unreadable: {exc}") from exc
    if not isinstance(body, dict) or body.get("format") != SNAPSHOT_FORMAT:
        raise SnapshotError(f"{path}: not a dve server snapshot")
    if body.get("version") != SNAPSHOT_VERSION:
        raise SnapshotError(f"{path}: snapshot version {body.get('version')!r}, "
                            f"this build reads {SNAPSHOT_VERSION}")
    return body


def restore_latest(world: World, world_hash: str, folder: Path) -> Restored:
    """Apply the newest readable snapshot of this world to ``world``."""
    problems = []
    for path in snapshot_files(folder):
        try:
            body = read_snapshot(path)
        except SnapshotError as exc:
            problems.append(str(exc))
            continue
        if body["world_hash"] != world_hash:
            raise SnapshotError(f"{path}: taken of another world file (hash differs)")
        ids = np.asarray(body["id"], np.int64)
        if not world.alive(ids).all():
            raise SnapshotError(f"{path}: bodies missing from the world file")
        rows = world.rows(ids)
        for name in _SAVED:
            dtype, shape, raw = body[name]
            getattr(world, name)[rows] = np.frombuffer(raw, np.dtype(dtype)).reshape(shape)
        world.time = float(body["time"])
        sequences = {int(k): int(v) for k, v in body["sequences"].items()}
        return Restored(path, world.time, sequences, len(ids))
    detail = "; ".join(problems) if problems else "none found"
    raise SnapshotError(f"no usable snapshot in {folder}: {detail}")
