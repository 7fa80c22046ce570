"""Disk snapshots and ``--restore`` (issue #24, items 10-12) and ``dve status --secret``.

The pure parts run in-process: what a snapshot holds, the names and their order, every
check on load (each malformed file is skipped with its reason, never a traceback). The
real server, in a private network namespace: a restore after a SIGTERM with an avatar
connected, snapshots across a restart without ``--restore``, bad files beside good ones,
and the exit code when none is good.
"""

from __future__ import annotations

import asyncio
import hashlib
import itertools
import json
import os
import sys
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from dve.protocol.extension import HapticStatePdu, TrackerSensor, TrackerStatePdu
from dve.protocol.records import EntityId
from dve.server.app import WORLD_LIMIT, Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.disk_snapshot import (
    HEADER,
    MAGIC,
    SNAPSHOT_VERSION,
    InvalidSnapshot,
    NoUsableSnapshot,
    SnapshotScope,
    SnapshotSeries,
    Stamp,
    disk_snapshot,
    read_snapshot,
    restore_latest,
    snapshot_files,
    write_atomic,
)
from dve.server.pipeline import run_tick
from dve.sim import World

from test_server_support import DEFAULT_WORLD_ENTITIES, TestClient, late_join_snapshot, run_server

EXAMPLES = itertools.count()
OLD, NEW = Stamp(1_700_000_000_000, 1, "0000000a"), Stamp(1_700_000_100_000, 1, "0000000b")
SECRET = "a shared secret of the test"


def _fresh() -> tuple[World, SnapshotScope]:
    """The default world as its file builds it, and its snapshot scope."""
    loaded, world_hash = load_server_world(None)
    return loaded.world, SnapshotScope.of(loaded.world, world_hash, WORLD_LIMIT)


def _write(folder: Path, stamp: Stamp, world: World | None = None,
           change: Any = None) -> Path:
    """A snapshot file of ``world`` (default: the world file's) with its body map edited by
    ``change`` and sealed again with a correct checksum, so only the edit is wrong."""
    if world is None:
        world = _fresh()[0]
    scope = _fresh()[1]
    data = disk_snapshot(world, scope, {0: 7}, stamp)
    if change is not None:
        body = msgpack.unpackb(data[HEADER.size:], strict_map_key=False)
        body = change(body) or body
        data = _sealed(msgpack.packb(body, use_bin_type=True))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / stamp.name
    path.write_bytes(data)
    return path


def _sealed(packed: bytes, version: int = SNAPSHOT_VERSION) -> bytes:
    return HEADER.pack(MAGIC, version, len(packed), hashlib.sha256(packed).digest()) + packed


def _restore(folder: Path) -> tuple[Any, World, list[tuple[Path, str]]]:
    world, scope = _fresh()
    skipped: list[tuple[Path, str]] = []
    restored = restore_latest(world, scope, folder, lambda p, r: skipped.append((p, r)))
    return restored, world, skipped


def _column(body: dict, name: str) -> np.ndarray:
    dtype, shape, raw = body[name]
    return np.frombuffer(raw, np.dtype(dtype)).reshape(shape).copy()


def _set(body: dict, name: str, values: np.ndarray) -> None:
    body[name] = [values.dtype.str, list(values.shape), values.tobytes()]


# --------------------------------------------------------------------------- item 10


def test_a_snapshot_taken_with_session_bodies_restores_without_them(tmp_path) -> None:
    """An avatar, its two tracked hands and a haptic tool were in the world: the snapshot
    holds the world file's bodies only, and it restores."""
    loaded, world_hash = load_server_world(None)
    scope = SnapshotScope.of(loaded.world, world_hash, WORLD_LIMIT)
    server = Server(ServerSettings(), loaded, world_hash)
    welcome = server.clients.join(1, "walker", ("127.0.0.1", 9), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)
    sensors = tuple(TrackerSensor(sensor=i, position=(2.0, -6.0, 1.0 + i / 10),
                                  orientation=(0, 0, 0, 1), timestamp=0.0) for i in range(3))
    assert server.tracker_state(session, TrackerStatePdu(entity_id=welcome.avatar,
                                                         sensors=sensors))
    tool = server.clients.join(2, "tool", ("127.0.0.1", 10), False, True, 0.0)
    server.haptic_state(server.sessions.get(tool.session_token), HapticStatePdu(
        entity_id=EntityId(tool.site, 1, 1), tool_position=(3.0, 3.0, 0.5),
        tool_orientation=(0, 0, 0, 1), tool_velocity=(0, 0, 0), commanded_force=(0, 0, 0),
        timestamp=0.0))
    for _ in range(30):
        run_tick(server)
    assert server.world.count >= DEFAULT_WORLD_ENTITIES + 4  # avatar, 2 hands, tool
    path = _write(tmp_path, NEW, server.world)
    restored, world, skipped = _restore(tmp_path)
    assert not skipped and restored.path == path and restored.removed == 0
    assert restored.bodies == len(scope.bodies) and world.count == DEFAULT_WORLD_ENTITIES
    rows = server.world.rows(scope.bodies)
    assert np.array_equal(world.position[world.rows(scope.bodies)], server.world.position[rows])
    assert world.time == server.world.time and restored.sequences == {0: 7}


def test_a_body_that_left_the_world_is_left_out_and_removed_on_restore(tmp_path) -> None:
    world, scope = _fresh()
    fell, shot = (int(b) for b in scope.bodies[:2])
    world.position[world.row(fell)] = (1.0, 1.0, -5000.0)  # fell off the ground
    world.linear_velocity[world.row(shot)] = (2 * WORLD_LIMIT, 0.0, 0.0)
    _write(tmp_path, NEW, world)
    restored, fresh, skipped = _restore(tmp_path)
    assert not skipped and restored.removed == 2
    assert fell not in fresh and shot not in fresh
    assert fresh.count == DEFAULT_WORLD_ENTITIES - 2


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                 HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_round_trip_of_any_state_within_the_bounds(tmp_path, data) -> None:
    """Whatever state the moving bodies are in, within the checks, comes back bit for bit;
    those outside the bounds are removed."""
    world, scope = _fresh()
    n = len(scope.bodies)
    rows = world.rows(scope.bodies)
    span = st.floats(-1.0, 1.0)
    where = data.draw(hnp.arrays(np.float64, (n, 3), elements=span))
    outside = data.draw(hnp.arrays(np.bool_, n))
    position = np.clip(scope.low + (where + 1) / 2 * (scope.high - scope.low), scope.low,
                       scope.high)
    position[outside, 2] = scope.high[2] + 1.0
    world.position[rows] = position
    quaternions = data.draw(hnp.arrays(np.float64, (n, 4), elements=st.floats(-1, 1)))
    quaternions[np.linalg.norm(quaternions, axis=1) < 0.1] = (0.0, 0.0, 0.0, 1.0)
    world.orientation[rows] = quaternions / np.linalg.norm(quaternions, axis=1)[:, None]
    world.linear_velocity[rows] = data.draw(hnp.arrays(np.float64, (n, 3),
                                                       elements=st.floats(-50, 50)))
    world.angular_velocity[rows] = data.draw(hnp.arrays(np.float64, (n, 3),
                                                        elements=st.floats(-50, 50)))
    world.awake[rows] = data.draw(hnp.arrays(np.bool_, n))
    world.time = data.draw(st.floats(0, 1e7))
    folder = tmp_path / f"round-{next(EXAMPLES)}"
    path = _write(folder, NEW, world)
    snapshot = read_snapshot(path, *_fresh())
    assert np.array_equal(snapshot.ids, scope.bodies[~outside])
    assert np.array_equal(snapshot.columns["position"], position[~outside])
    restored, fresh, skipped = _restore(folder)
    assert not skipped and restored.removed == int(outside.sum())
    kept = scope.bodies[~outside]
    for name in ("position", "linear_velocity", "angular_velocity", "awake"):
        assert np.array_equal(getattr(fresh, name)[fresh.rows(kept)],
                              getattr(world, name)[world.rows(kept)])
    assert np.allclose(fresh.orientation[fresh.rows(kept)], world.orientation[world.rows(kept)])
    assert fresh.time == world.time


# --------------------------------------------------------------------------- item 11


@given(wall_ms=st.integers(0, 253_402_300_799_999), sequence=st.integers(1, 10**12),
       run_id=st.text("0123456789abcdef", min_size=8, max_size=8))
def test_a_name_carries_its_stamp(wall_ms, sequence, run_id) -> None:
    stamp = Stamp(wall_ms, sequence, run_id)
    assert Stamp.parse(stamp.name) == stamp


@given(st.lists(st.tuples(st.integers(0, 4_102_444_800_000), st.integers(1, 10**6)),
                min_size=2, max_size=10, unique=True))
def test_names_sort_by_wall_clock_then_sequence(stamps) -> None:
    by_name = sorted((Stamp(w, s, "00c0ffee") for w, s in stamps),
                     key=lambda stamp: (Stamp.parse(stamp.name) or stamp))
    assert [(s.wall_ms, s.sequence) for s in by_name] == sorted(stamps)


def test_a_new_run_sorts_above_every_file_already_there(tmp_path) -> None:
    """A folder whose newest file is a day ahead of the clock (a clock set back, or the
    previous run's later sequence in the same millisecond): the new run's files still
    sort newest, and pruning keeps them."""
    now = 1_800_000_000.0
    ahead = Stamp(int(now * 1000) + 86_400_000, 999, "ffffffff")
    (tmp_path / ahead.name).write_bytes(b"an old run's file")
    clock = iter([now, now - 5.0, now + 1.0])
    series = SnapshotSeries(tmp_path, clock=lambda: next(clock))
    written = []
    for _ in range(3):
        stamp = series.next()
        written.append(write_atomic(tmp_path, stamp.name, b"x", keep=3))
    assert snapshot_files(tmp_path) == written[::-1]
    stamps = [Stamp.parse(p.name) for p in written]
    assert stamps == sorted(stamps) and all(s > ahead for s in stamps)


def test_restart_without_restore_then_restore_takes_the_newest_run(tmp_path) -> None:
    """The first run ran 100 s of simulated time, the second only 1 s: its snapshots are
    kept (not pruned as they are written) and a restore takes the second run."""
    first = SnapshotSeries(tmp_path, clock=lambda: 1_800_000_000.0)
    world = _fresh()[0]
    world.time = 100.0
    for _ in range(3):
        stamp = first.next()
        write_atomic(tmp_path, stamp.name, disk_snapshot(world, _fresh()[1], {0: 50}, stamp),
                     keep=3)
    second = SnapshotSeries(tmp_path, clock=lambda: 1_800_000_060.0)
    world.time = 1.0
    for _ in range(2):
        stamp = second.next()
        newest = write_atomic(tmp_path, stamp.name,
                              disk_snapshot(world, _fresh()[1], {0: 5}, stamp), keep=3)
    names = [p.name for p in snapshot_files(tmp_path)]
    assert [second.run_id in n for n in names] == [True, True, False]
    restored, fresh, _ = _restore(tmp_path)
    assert restored.path == newest and fresh.time == 1.0 and restored.sequences == {0: 5}


# --------------------------------------------------------------------------- item 12


def _nan(body: dict) -> None:
    position = _column(body, "position")
    position[3, 1] = np.nan
    _set(body, "position", position)


def _shift_up(body: dict) -> None:
    _set(body, "position", _column(body, "position") + np.array([0.0, 0.0, 500.0]))


def _double_quaternion(body: dict) -> None:
    _set(body, "orientation", _column(body, "orientation") * 2.0)


def _duplicate_id(body: dict) -> None:
    ids = _column(body, "id")
    ids[1] = ids[0]
    _set(body, "id", ids)


def _foreign_id(body: dict) -> None:
    ids = _column(body, "id")
    ids[0] = 10**6
    _set(body, "id", ids)


def _fast(body: dict) -> None:
    _set(body, "linear_velocity", _column(body, "linear_velocity") + 2 * WORLD_LIMIT)


def _single_floats(body: dict) -> None:
    _set(body, "position", _column(body, "position").astype(np.float32))


BODY_EDITS = {
    "NaN position": (_nan, "not finite"),
    "world shifted 500 m up": (_shift_up, "outside the world's bounds"),
    "orientation not unit": (_double_quaternion, "unit quaternion"),
    "a body twice": (_duplicate_id, "twice"),
    "a body the world file lacks": (_foreign_id, "not a moving body"),
    "too fast": (_fast, "faster than"),
    "wrong dtype": (_single_floats, "dtype"),
    "wrong shape": (lambda b: b.__setitem__("orientation", [b["orientation"][0],
                                                            [1, 4], b["orientation"][2]]),
                    "shape"),
    "time is a string": (lambda b: b.__setitem__("time", "soon"), "time is"),
    "sequence numbers not a map": (lambda b: b.__setitem__("sequences", [1]), "not a map"),
    "negative sequence number": (lambda b: b.__setitem__("sequences", {0: -1}),
                                 "a sequence number"),
    "column not a triple": (lambda b: b.__setitem__("position", 7), "not [dtype"),
    "field missing": (lambda b: b.__delitem__("awake"), "fields differ"),
    "not a map": (lambda b: [1, 2, 3], "not a map"),
    "another world file": (lambda b: b.__setitem__("world_hash", "0" * 64), "another world"),
    "name and contents disagree": (lambda b: b.__setitem__("sequence", 99), "the name says"),
}


def _bytes_edit(edit: Any) -> Any:
    def write(folder: Path) -> Path:
        path = _write(folder, NEW)
        path.write_bytes(edit(path.read_bytes()))
        return path
    return write


def _flip(data: bytes) -> bytes:
    return data[:-10] + bytes([data[-10] ^ 0x01]) + data[-9:]


FILE_EDITS = {
    "truncated": (_bytes_edit(lambda d: d[:len(d) // 2]), "truncated"),
    "empty": (_bytes_edit(lambda d: b""), "truncated"),
    "random bytes": (_bytes_edit(lambda d: os.urandom(len(d))), "not a dve server snapshot"),
    "bad checksum": (_bytes_edit(_flip), "checksum mismatch"),
    "wrong version": (_bytes_edit(lambda d: _sealed(d[HEADER.size:], version=7)),
                      "snapshot version 7"),
    "nested 3000 deep": (_bytes_edit(lambda d: _sealed(b"\x91" * 3000 + b"\x90")), "msgpack"),
    "too large": (_bytes_edit(lambda d: d + b"\0" * (1 << 20)), "larger than"),
    "a pipe": (lambda folder: os.mkfifo(folder / NEW.name) or folder / NEW.name,
               "not a regular file"),
    "old v1 name": (lambda folder: _write(folder, NEW).rename(
        folder / "snapshot-000000000012345.dvesnap"), "the name is not"),
}


@pytest.mark.parametrize("case", [*BODY_EDITS, *FILE_EDITS])
def test_a_bad_newest_file_is_skipped_with_its_reason_and_the_good_one_used(
        tmp_path, case) -> None:
    good = _write(tmp_path, OLD)
    if case in BODY_EDITS:
        change, reason = BODY_EDITS[case]
        bad = _write(tmp_path, NEW, change=change)
    else:
        make, reason = FILE_EDITS[case]
        bad = make(tmp_path)
    restored, _, skipped = _restore(tmp_path)
    assert restored.path == good
    assert [path for path, _ in skipped] == [bad]
    assert reason in skipped[0][1], skipped


def test_no_good_file_is_an_error_and_no_file_at_all_is_none(tmp_path) -> None:
    assert _restore(tmp_path / "missing")[0] is None
    assert _restore(tmp_path)[0] is None
    _write(tmp_path, OLD, change=_nan)
    (tmp_path / NEW.name).write_bytes(b"\x93garbage")
    with pytest.raises(NoUsableSnapshot, match=f"2 skipped, the newest, {NEW.name}: truncated"):
        _restore(tmp_path)


msgpack_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats()
    | st.text(max_size=20) | st.binary(max_size=40),
    lambda inner: st.lists(inner, max_size=5)
    | st.dictionaries(st.text(max_size=12) | st.integers(-5, 5), inner, max_size=5),
    max_leaves=30)


def _body_fields() -> list[str]:
    world, scope = _fresh()
    return sorted(msgpack.unpackb(disk_snapshot(world, scope, {}, NEW)[HEADER.size:]))


@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(field=st.sampled_from(_body_fields()), value=msgpack_values, raw=st.binary(max_size=300))
def test_any_malformed_content_is_one_invalid_snapshot_never_a_crash(tmp_path, field, value,
                                                                     raw) -> None:
    """Fuzz: arbitrary bytes behind a valid header and checksum, and a valid body with any
    one field replaced by any msgpack value, give InvalidSnapshot (or a valid file)."""
    world, scope = _fresh()
    path = tmp_path / NEW.name
    for data in (_sealed(raw), None):
        if data is None:
            body = msgpack.unpackb(disk_snapshot(world, scope, {}, NEW)[HEADER.size:])
            body[field] = value
            data = _sealed(msgpack.packb(body, use_bin_type=True))
        path.write_bytes(data)
        try:
            read_snapshot(path, world, scope)
        except InvalidSnapshot as exc:
            assert exc.path == path and "\n" not in exc.reason


# --------------------------------------------------------------------------- the real server


def _log_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def _serve(folder: Path, *more: str) -> tuple[str, ...]:
    return ("--tick-hz", "30", "--snapshot-dir", str(folder), "--log-json", *more)


@pytest.mark.netns
async def test_restore_after_a_sigterm_with_an_avatar_connected(netns, tmp_path) -> None:
    """The final snapshot, written while an avatar was in the world, brings the world
    back; the avatar does not come back (its session is gone)."""
    folder = tmp_path / "snapshots"
    with run_server(netns, *_serve(folder, "--snapshot-interval", "0.5")) as first:
        async with TestClient.connect("walker") as walker:
            await walker.join(wants_avatar=True)
            await walker.heartbeat_for(1.2)
            code, took = first.stop()
    assert code == 0 and took < 2.0
    (final, *_) = snapshot_files(folder)
    saved = read_snapshot(final, *_fresh())
    with run_server(netns, *_serve(folder, "--restore")) as second:
        async with TestClient.connect("after") as watch:
            welcome = await watch.join(wants_avatar=False)
            header, states = await late_join_snapshot(welcome.session_token)
        second.stop()
        log = _log_lines(second.log())
    restored = next(line for line in log if line["event"] == "restored")
    assert restored["path"] == str(final) and restored["bodies"] == len(saved.ids)
    assert not [line for line in log if line["event"] == "snapshot_skipped"]
    assert len(states) == DEFAULT_WORLD_ENTITIES and header["simulation_time"] >= saved.time
    where = {s.entity_id.entity: tuple(s.location) for s in states}
    resting = ~saved.columns["awake"]
    assert resting.sum() > 10
    for body, position in zip(saved.ids[resting].tolist(),
                              saved.columns["position"][resting].tolist(), strict=True):
        assert np.allclose(where[body + 1], position, atol=0.02), body


@pytest.mark.netns
async def test_a_restart_without_restore_keeps_its_snapshots(netns, tmp_path) -> None:
    """The first run's simulated time runs ahead of the second's: the second run's files
    are still the newest, kept, and a later --restore takes them."""
    folder = tmp_path / "snapshots"
    with run_server(netns, *_serve(folder, "--snapshot-interval", "0.3")) as first:
        await asyncio.sleep(3.2)  # periodic snapshots come with the once-a-second chores
        first.stop()
    first_runs = {Stamp.parse(p.name).run_id for p in snapshot_files(folder)}
    with run_server(netns, *_serve(folder, "--snapshot-interval", "0.3")) as second:
        await asyncio.sleep(2.2)
        second.stop()
    files = snapshot_files(folder)
    runs = [Stamp.parse(p.name).run_id for p in files]
    assert len(files) == 3 and runs[0] not in first_runs and runs.count(runs[0]) >= 2
    with run_server(netns, *_serve(folder, "--restore")) as third:
        third.stop()
        restored = next(line for line in _log_lines(third.log())
                        if line["event"] == "restored")
    assert restored["path"] == str(files[0])


@pytest.mark.netns
def test_bad_files_are_skipped_and_logged_and_the_newest_good_one_restored(netns,
                                                                          tmp_path) -> None:
    folder = tmp_path / "snapshots"
    world = _fresh()[0]
    world.time = 12.5
    good = _write(folder, OLD, world)
    older = _write(folder, Stamp(OLD.wall_ms - 1000, 1, OLD.run_id))
    bad = {
        _write(folder, Stamp(NEW.wall_ms + 1, 1, "000000c1"), change=_nan): "not finite",
        _write(folder, Stamp(NEW.wall_ms + 2, 1, "000000c2"), change=_shift_up): "bounds",
        _write(folder, Stamp(NEW.wall_ms + 3, 1, "000000c3")): "truncated",
        _write(folder, Stamp(NEW.wall_ms + 4, 1, "000000c4")): "not a dve server snapshot",
        _write(folder, Stamp(NEW.wall_ms + 5, 1, "000000c5")): "checksum mismatch",
    }
    truncated, random, flipped = list(bad)[2:]
    truncated.write_bytes(truncated.read_bytes()[:100])
    random.write_bytes(os.urandom(3000))
    flipped.write_bytes(_flip(flipped.read_bytes()))
    with run_server(netns, *_serve(folder, "--restore")) as server:
        server.stop()
        log = _log_lines(server.log())
    skipped = {line["path"]: line["reason"] for line in log
               if line["event"] == "snapshot_skipped"}
    assert skipped.keys() == {str(p) for p in bad}
    assert all(reason in skipped[str(path)] for path, reason in bad.items()), skipped
    restored = next(line for line in log if line["event"] == "restored")
    assert restored["path"] == str(good) != str(older) and restored["simulation_time"] == 12.5


@pytest.mark.netns
def test_restore_with_no_good_file_exits_2_in_one_line_and_with_none_starts(netns,
                                                                           tmp_path) -> None:
    folder = tmp_path / "snapshots"
    argv = [sys.executable, "-m", "dve", "server", "--metrics-port", "0", "--restore",
            "--snapshot-dir", str(folder)]
    with run_server(netns, *_serve(folder, "--restore")) as server:  # nothing to restore
        server.stop()
        assert any(line["event"] == "restore_found_nothing"
                   for line in _log_lines(server.log()))
    for name in os.listdir(folder):
        (folder / name).unlink()  # the final snapshot of that run
    _write(folder, OLD, change=_shift_up)
    (folder / NEW.name).write_bytes(msgpack.packb({"format": "dve-server-snapshot"}))
    done = netns.run(argv, timeout=30)
    lines = done.stderr.splitlines()
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and "cannot_start" in lines[-1]
    assert "no usable snapshot" in lines[-1] and NEW.name in lines[-1]
    assert sum("snapshot_skipped" in line for line in lines) == 2


@pytest.mark.netns
def test_status_talks_to_a_server_with_a_secret(netns) -> None:
    status = [sys.executable, "-m", "dve", "status", "--json", "--timeout", "2"]
    with run_server(netns, "--tick-hz", "30", "--secret", SECRET):
        signed = netns.run([*status, "--secret", SECRET], timeout=20)
        from_env = netns.run(status, timeout=20, env={**os.environ, "DVE_SECRET": SECRET})
        unsigned = netns.run(status, timeout=20,
                             env={k: v for k, v in os.environ.items() if k != "DVE_SECRET"})
    assert signed.returncode == 0, signed.stderr
    stats = json.loads(signed.stdout)
    assert stats["entities"] == DEFAULT_WORLD_ENTITIES and type(stats["entities"]) is int
    assert type(stats["clients"]) is int and type(stats["tick_p99_ms"]) is float
    assert from_env.returncode == 0, from_env.stderr
    assert unsigned.returncode == 1 and "no answer" in unsigned.stderr
