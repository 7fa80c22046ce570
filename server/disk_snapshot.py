"""On-disk world snapshots: what ``dve server --restore`` starts from.

What a snapshot holds, and why:

* the world file's moving bodies (dynamic and kinematic; static ones never move): position,
  orientation, velocities and sleep state, plus the simulation time and the event sequence
  numbers, so the event stream continues rather than restarts;
* not the session bodies (avatars, hands, haptic tools): sessions do not survive a restart
  (clients rejoin and get new ones), so their bodies would only be orphans;
* not a world-file body that has left the world (see :class:`SnapshotScope`): it is gone,
  and a restore removes it, as the running server had lost it.

Names and order: ``snapshot-<UTC yyyymmddThhmmss.mmm>Z-<run id>-<sequence>.dvesnap``. The
run id is random per server process, the sequence counts its snapshots, and the stamp never
goes below the newest snapshot already in the folder (nor below the run's previous one), so
a new file always sorts newest, after a restart without ``--restore`` or a clock set back
too. Pruning to ``snapshot_keep`` files therefore deletes old runs' files, never the one
just written, and ``--restore`` takes the newest run. The stamp is stored inside as well and
must match the name.

A file is a header (magic ``DVESNAP\\0``, version u32, body length u64, SHA-256 of the
body) and the msgpack body. It is written to a temporary file, fsynced, renamed and the
folder fsynced: a crash leaves the old file or the new one, never half of one.

Loading checks everything before it changes the world: the name, the size, the header, the
length, the checksum, every field's type, dtype and shape, the ids (the world file's moving
bodies, each once), finite values, unit quaternions, speeds and positions within the world's
bounds. A file that fails a check is skipped with its reason, and the newest good one is
applied.
"""

from __future__ import annotations

import calendar
import hashlib
import hmac
import math
import os
import re
import secrets
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from dve.sim import BodyKind, ShapeType, World
from dve.sim.quat import normalize

MAGIC = b"DVESNAP\x00"
SNAPSHOT_VERSION = 2
#: magic, version, body length, SHA-256 of the body
HEADER = struct.Struct(">8sIQ32s")
SUFFIX = ".dvesnap"
#: Metres a saved body may lie outside the box around the world file's bodies.
BOUNDS_MARGIN = 100.0
#: How far a saved orientation's length may be from 1 (it is renormalized on restore).
UNIT_TOLERANCE = 1e-3
#: A file above BYTES_FIXED + BYTES_PER_BODY per moving body is refused unread (one body
#: takes 121 bytes).
BYTES_FIXED = 64 << 10
BYTES_PER_BODY = 256
#: Per-body state a snapshot keeps.
SAVED = ("position", "orientation", "linear_velocity", "angular_velocity", "awake",
         "sleep_time")
_FLOATS = ("position", "orientation", "linear_velocity", "angular_velocity", "sleep_time")
_KEYS = frozenset(("world_hash", "run_id", "sequence", "wall_ms", "time", "sequences", "id",
                   *SAVED))
_NAME = re.compile(r"snapshot-(\d{8}T\d{6})\.(\d{3})Z-([0-9a-f]{8})-(\d{6,18})"
                   + re.escape(SUFFIX))
_NAME_FORM = f"snapshot-<UTC yyyymmddThhmmss.mmm>Z-<run id>-<sequence>{SUFFIX}"
_MAX_INT = (1 << 63) - 1


class SnapshotError(RuntimeError):
    """A disk snapshot cannot be restored."""


class InvalidSnapshot(SnapshotError):
    """One file failed a check; ``reason`` says which."""

    def __init__(self, path: Path, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


class NoUsableSnapshot(SnapshotError):
    """The folder holds snapshots and none of them passes the checks."""


# --------------------------------------------------------------------------- names


@dataclass(frozen=True, order=True)
class Stamp:
    """A snapshot's place in the order: wall clock (ms since the epoch, UTC), then the
    sequence within its run (the run id only breaks ties between runs)."""

    wall_ms: int
    sequence: int
    run_id: str

    @property
    def name(self) -> str:
        seconds, ms = divmod(self.wall_ms, 1000)
        when = time.strftime("%Y%m%dT%H%M%S", time.gmtime(seconds))
        return f"snapshot-{when}.{ms:03d}Z-{self.run_id}-{self.sequence:06d}{SUFFIX}"

    @classmethod
    def parse(cls, name: str) -> Stamp | None:
        """The stamp a file name carries, None if it is not a snapshot name."""
        match = _NAME.fullmatch(name)
        if match is None:
            return None
        when, ms, run_id, sequence = match.groups()
        try:
            seconds = calendar.timegm(time.strptime(when, "%Y%m%dT%H%M%S"))
        except ValueError:  # a month 13 and the like
            return None
        return cls(seconds * 1000 + int(ms), int(sequence), run_id)


def _stamped(folder: Path) -> list[tuple[Stamp, Path]]:
    found = ((Stamp.parse(p.name), p) for p in folder.glob(f"snapshot-*{SUFFIX}"))
    return sorted(((s, p) for s, p in found if s is not None), reverse=True)


def snapshot_files(folder: Path) -> list[Path]:
    """The snapshots in ``folder``, newest first (files not named like one are left out)."""
    return [path for _, path in _stamped(folder)]


class SnapshotSeries:
    """The stamps of one server process's snapshots (the module docstring says why)."""

    def __init__(self, folder: Path, clock: Callable[[], float] = time.time,
                 run_id: str | None = None) -> None:
        self.folder = folder
        self.run_id = run_id or secrets.token_hex(4)
        self.clock = clock
        self._sequence = 0
        newest = _stamped(folder)
        self._floor_ms = newest[0][0].wall_ms + 1 if newest else 0

    def next(self) -> Stamp:
        self._sequence += 1
        self._floor_ms = max(self._floor_ms, int(self.clock() * 1000))
        return Stamp(self._floor_ms, self._sequence, self.run_id)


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


# --------------------------------------------------------------------------- scope


def _reach(world: World) -> np.ndarray:
    """How far each body extends from its position (planes and meshes: 0; a mesh's
    triangles count on their own)."""
    kind, dims = world.shape_type, world.shape_dims
    return np.select([kind == ShapeType.SPHERE, kind == ShapeType.CAPSULE,
                      kind == ShapeType.BOX],
                     [dims[:, 0], dims[:, 0] + dims[:, 1], np.linalg.norm(dims, axis=1)], 0.0)


@dataclass(frozen=True)
class SnapshotScope:
    """What a snapshot of one world file covers and where its bodies may be.

    ``bodies``: the ids of the world file's moving bodies. A saved body lies within the box
    around the origin and every world-file body (each grown by its size, meshes by their
    triangles), grown by
    :data:`BOUNDS_MARGIN` on every side, moves at most ``speed_limit`` m/s, has finite
    values and a unit orientation. One that does not is left out when a snapshot is taken
    (it has left the world) and makes a file invalid when one is read (a world shifted
    500 m up, NaN positions).
    """

    world_hash: str
    bodies: np.ndarray
    low: np.ndarray
    high: np.ndarray
    speed_limit: float

    @classmethod
    def of(cls, world: World, world_hash: str, speed_limit: float,
           margin: float = BOUNDS_MARGIN) -> SnapshotScope:
        """The scope of a world as its file built it, before any session joined."""
        reach = _reach(world)[:, None]
        corners = [world.position - reach, world.position + reach,
                   *(m.triangles.reshape(-1, 3) for m in world.meshes if m is not None)]
        points = np.concatenate(corners)
        low = points.min(axis=0, initial=0.0) - margin
        high = points.max(axis=0, initial=0.0) + margin
        return cls(world_hash, np.sort(world.id[world.kind != BodyKind.STATIC]), low, high,
                   speed_limit)

    def problems(self, columns: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray]]:
        """Each check that ``columns`` (the SAVED state of some bodies) can fail, with the
        rows that fail it."""
        position, orientation = columns["position"], columns["orientation"]
        finite = np.ones(len(position), bool)
        for name in _FLOATS:
            column = columns[name]
            finite &= np.isfinite(column).all(axis=tuple(range(1, column.ndim)))
        with np.errstate(invalid="ignore", over="ignore"):
            return [
                ("a value is not finite", ~finite),
                ("its orientation is not a unit quaternion",
                 ~(np.abs(np.linalg.norm(orientation, axis=1) - 1.0) <= UNIT_TOLERANCE)),
                (f"it moves faster than {self.speed_limit:g} m/s",
                 ~(np.abs(columns["linear_velocity"]) <= self.speed_limit).all(axis=1)),
                (f"its position is outside the world's bounds ({_box(self.low, self.high)})",
                 ~((position >= self.low) & (position <= self.high)).all(axis=1)),
                ("its sleep time is negative", ~(columns["sleep_time"] >= 0.0)),
            ]

    def saved_rows(self, world: World) -> np.ndarray:
        """The rows a snapshot of ``world`` keeps: the world file's moving bodies that pass
        every check. World ids are never reused, so no session body is among them."""
        rows = np.flatnonzero(np.isin(world.id, self.bodies))
        bad = np.zeros(len(rows), bool)
        for _, failing in self.problems({n: getattr(world, n)[rows] for n in SAVED}):
            bad |= failing
        return rows[~bad]


def _box(low: np.ndarray, high: np.ndarray) -> str:
    return " ".join(f"{a:.6g}..{b:.6g}" for a, b in zip(low.tolist(), high.tolist(),
                                                        strict=True))


# --------------------------------------------------------------------------- writing


def _column(values: np.ndarray) -> list[Any]:
    return [values.dtype.str, list(values.shape), values.tobytes()]


def disk_snapshot(world: World, scope: SnapshotScope, sequences: dict[int, int],
                  stamp: Stamp) -> bytes:
    """The bytes of the snapshot file ``stamp.name``: the world file's moving bodies of
    ``world``, its time and the event ``sequences``."""
    rows = scope.saved_rows(world)
    body: dict[str, Any] = {
        "world_hash": scope.world_hash,
        "run_id": stamp.run_id,
        "sequence": stamp.sequence,
        "wall_ms": stamp.wall_ms,
        "time": float(world.time),
        "sequences": {int(k): int(v) for k, v in sequences.items()},
        "id": _column(world.id[rows]),
    }
    for name in SAVED:
        body[name] = _column(getattr(world, name)[rows])
    packed = msgpack.packb(body, use_bin_type=True)
    return HEADER.pack(MAGIC, SNAPSHOT_VERSION, len(packed),
                       hashlib.sha256(packed).digest()) + packed


# --------------------------------------------------------------------------- reading


class _Bad(ValueError):
    """One check failed (the reason, without the file's name)."""


@dataclass(frozen=True)
class Snapshot:
    """One file's checked contents."""

    path: Path
    stamp: Stamp
    time: float
    sequences: dict[int, int]
    ids: np.ndarray
    columns: dict[str, np.ndarray]


@dataclass(frozen=True)
class Restored:
    """What ``--restore`` applied."""

    path: Path
    time: float
    sequences: dict[int, int]
    bodies: int
    removed: int


def _body(data: bytes) -> dict[Any, Any]:
    """The msgpack body inside a file's bytes, after the header and checksum checks."""
    if len(data) < HEADER.size:
        raise _Bad(f"truncated: {len(data)} bytes, the header alone is {HEADER.size}")
    magic, version, length, digest = HEADER.unpack_from(data)
    if magic != MAGIC:
        raise _Bad("not a dve server snapshot (no DVESNAP header; files of dve before "
                   f"snapshot version {SNAPSHOT_VERSION} are not read)")
    if version != SNAPSHOT_VERSION:
        raise _Bad(f"snapshot version {version}, this build reads {SNAPSHOT_VERSION}")
    packed = data[HEADER.size:]
    if len(packed) != length:
        raise _Bad(f"truncated or padded: body of {len(packed)} bytes, header says {length}")
    if not hmac.compare_digest(hashlib.sha256(packed).digest(), digest):
        raise _Bad("checksum mismatch (SHA-256 of the body)")
    try:
        body = msgpack.unpackb(packed, raw=False, strict_map_key=False, max_str_len=256,
                               max_bin_len=length, max_array_len=8, max_map_len=64,
                               max_ext_len=0)
    except (ValueError, TypeError, RecursionError, msgpack.UnpackException) as exc:
        raise _Bad(f"body is not a snapshot's msgpack ({type(exc).__name__})") from None
    if not isinstance(body, dict):
        raise _Bad(f"body is a {type(body).__name__}, not a map")
    keys = {str(k) for k in body}
    if keys != _KEYS:
        raise _Bad(f"body fields differ: missing {sorted(_KEYS - keys)}, "
                   f"unknown {sorted(keys - _KEYS)[:5]}")
    return body


def _integer(value: Any, what: str, low: int, high: int) -> int:
    if type(value) is not int or not low <= value <= high:
        raise _Bad(f"{what} is {value!r:.40}, not an integer in {low}..{high}")
    return value


def _array(value: Any, what: str, reference: np.ndarray, rows: int | None) -> np.ndarray:
    """A ``[dtype, shape, bytes]`` column: the reference column's dtype and row shape."""
    if not (isinstance(value, list) and len(value) == 3 and isinstance(value[0], str)
            and isinstance(value[1], list) and isinstance(value[2], bytes)):
        raise _Bad(f"{what} is not [dtype, shape, bytes]")
    dtype, shape, raw = value
    expected = reference.dtype.str
    if dtype != expected:
        raise _Bad(f"{what} has dtype {dtype!r:.20}, expected {expected!r}")
    if not shape or not all(type(n) is int for n in shape) or shape[0] < 0 \
            or tuple(shape[1:]) != reference.shape[1:] or (rows is not None and shape[0] != rows):
        raise _Bad(f"{what} has shape {shape!r:.40}, expected "
                   f"{[rows if rows is not None else 'n', *reference.shape[1:]]}")
    needed = math.prod(shape) * reference.dtype.itemsize
    if len(raw) != needed:
        raise _Bad(f"{what} holds {len(raw)} bytes, its shape needs {needed}")
    return np.frombuffer(raw, reference.dtype).reshape(shape)


def _contents(body: dict[Any, Any], path: Path, stamp: Stamp, world: World,
              scope: SnapshotScope) -> Snapshot:
    if body["world_hash"] != scope.world_hash:
        raise _Bad("taken of another world file (hash differs)")
    if not isinstance(body["run_id"], str):
        raise _Bad("run_id is not a string")
    inside = Stamp(_integer(body["wall_ms"], "wall_ms", 0, _MAX_INT),
                   _integer(body["sequence"], "sequence", 1, _MAX_INT), body["run_id"])
    if inside != stamp:
        raise _Bad(f"the name says {stamp}, the contents say {inside}")
    sim_time = body["time"]
    if type(sim_time) is not float or not (math.isfinite(sim_time) and sim_time >= 0.0):
        raise _Bad(f"time is {sim_time!r:.40}, not a finite float >= 0")
    sequences = body["sequences"]
    if not isinstance(sequences, dict):
        raise _Bad("sequences is not a map")
    sequences = {_integer(k, "a channel", 0, 0xFFFFFFFF):
                 _integer(v, "a sequence number", 0, _MAX_INT) for k, v in sequences.items()}
    ids = _array(body["id"], "id", world.id, None)
    if len(np.unique(ids)) != len(ids):
        raise _Bad("id lists a body twice")
    foreign = ids[~np.isin(ids, scope.bodies) | ~world.alive(ids)]
    if len(foreign):
        raise _Bad(f"body {int(foreign[0])} is not a moving body of the world file")
    columns = {name: _array(body[name], name, getattr(world, name), len(ids)) for name in SAVED}
    for problem, failing in scope.problems(columns):
        if failing.any():
            raise _Bad(f"body {int(ids[np.argmax(failing)])}: {problem}")
    return Snapshot(path, stamp, sim_time, sequences, ids, columns)


def read_snapshot(path: Path, world: World, scope: SnapshotScope) -> Snapshot:
    """One file's contents, every field checked against ``world`` (as its file built it);
    :class:`InvalidSnapshot` names the first problem."""
    stamp = Stamp.parse(path.name)
    if stamp is None:
        raise InvalidSnapshot(path, f"the name is not {_NAME_FORM}")
    if not path.is_file():  # a pipe would block the start, a folder cannot be read
        raise InvalidSnapshot(path, "not a regular file")
    limit = BYTES_FIXED + BYTES_PER_BODY * len(scope.bodies)
    try:
        with open(path, "rb") as handle:
            data = handle.read(limit + 1)
    except OSError as exc:
        raise InvalidSnapshot(path, f"unreadable: {exc.strerror or exc}") from None
    try:
        if len(data) > limit:
            raise _Bad(f"larger than {limit} bytes, the most a snapshot of this world takes")
        return _contents(_body(data), path, stamp, world, scope)
    except _Bad as exc:
        raise InvalidSnapshot(path, str(exc)) from None


def _apply(world: World, scope: SnapshotScope, snapshot: Snapshot) -> int:
    """Put the snapshot's state into ``world``; remove the moving bodies it lacks (they
    had left the world). Returns how many were removed."""
    rows = world.rows(snapshot.ids)
    for name, column in snapshot.columns.items():
        getattr(world, name)[rows] = column
    world.orientation[rows] = normalize(world.orientation[rows])
    gone = np.setdiff1d(scope.bodies, snapshot.ids)
    gone = gone[world.alive(gone)]
    if len(gone):
        world.remove(gone)
    world.time = snapshot.time
    return len(gone)


def restore_latest(world: World, scope: SnapshotScope, folder: Path,
                   on_skip: Callable[[Path, str], None]) -> Restored | None:
    """Apply the newest good snapshot in ``folder`` to ``world`` (as its file built it).

    Every file skipped goes to ``on_skip`` with its reason, files not named like a
    snapshot included. None when the folder holds no snapshot file at all;
    :class:`NoUsableSnapshot` when it holds some and none passes the checks.
    """
    candidates = sorted(folder.glob(f"snapshot-*{SUFFIX}"))
    if not candidates:
        return None
    named = snapshot_files(folder)
    reasons: dict[Path, str] = {}
    for path in [p for p in candidates if p not in named] + named:
        try:
            snapshot = read_snapshot(path, world, scope)
        except InvalidSnapshot as exc:
            reasons[path] = exc.reason
            on_skip(path, exc.reason)
            continue
        removed = _apply(world, scope, snapshot)
        return Restored(path, snapshot.time, snapshot.sequences, len(snapshot.ids), removed)
    newest = named[0] if named else candidates[-1]
    raise NoUsableSnapshot(f"no usable snapshot in {folder}: {len(candidates)} skipped, "
                           f"the newest, {newest.name}: {reasons[newest]}")
