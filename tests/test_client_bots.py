"""Scripted behaviours, keyboard steering and the terminal view, without a network."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest
from rich.console import Console

from dve.client.chat import ChatLine
from dve.client.console.bots import (
    BotSpecError,
    Circle,
    Follow,
    Patrol,
    Wander,
    load_patrol,
    make_bot,
)
from dve.client.console.keyboard import Keyboard
from dve.client.console.view import map_cells, render, stats_line
from dve.client.errors import PatrolFileError
from dve.client.remote import Frame, RemoteEntities, entity_key
from dve.protocol.batch import EntityStateBatch
from dve.protocol.records import EntityId

ME = entity_key((1, 1, 1))


def world(positions: list[tuple[float, float, float]]) -> Frame:
    batch = EntityStateBatch.zeros(len(positions))
    batch.entity_id[:] = [(1, 1, i + 1) for i in range(len(positions))]
    batch.location[:] = positions
    batch.marking[:] = [b"me", b"target", b"crate"][: len(positions)]
    remote = RemoteEntities()
    remote.apply_states(0.0, batch)
    return remote.frame(0.0)


def walk(bot, start, frame: Frame, seconds: float, dt: float = 0.05) -> np.ndarray:
    """Integrate the bot's wish like a server would; returns the path."""
    me = np.array(start, float)
    path = [me.copy()]
    for step in range(int(seconds / dt)):
        velocity, _ = bot.steer(step * dt, me, frame)
        me = me + velocity * dt
        path.append(me.copy())
    return np.array(path)


def test_circle_stays_on_its_circle() -> None:
    path = walk(Circle(radius=4.0, speed=2.0), (4.0, 0.0, 0.0), world([(4, 0, 0)]), 20.0)
    radius = np.linalg.norm(path[:, :2], axis=1)  # centre is the start minus (r, 0)
    assert np.abs(radius - 4.0).max() < 0.2
    angles = np.unwrap(np.arctan2(path[:, 1], path[:, 0]))
    assert angles[-1] - angles[0] > 2 * np.pi  # went round at least once


def test_follow_closes_in_and_keeps_its_distance() -> None:
    frame = world([(0, 0, 0), (10, 5, 0)])
    path = walk(Follow(entity_key((1, 1, 2)), speed=3.0, distance=2.0), (0, 0, 0), frame, 10.0)
    gap = np.linalg.norm(path[-1, :2] - [10, 5])
    assert gap == pytest.approx(2.0, abs=0.1)
    lost = Follow(entity_key((9, 9, 9)))
    assert not lost.steer(0.0, np.zeros(3), frame)[0].any()


def test_patrol_visits_waypoints_in_order(tmp_path: Path) -> None:
    route = tmp_path / "route.txt"
    route.write_text("# a square\n0 0\n5,0\n5 5 0\n0 5\n")
    points = load_patrol(route)
    assert points.shape == (4, 3)
    bot = Patrol(points, speed=2.0)
    path = walk(bot, (0, 0, 0), world([(0, 0, 0)]), 9.0)
    for corner in points[1:]:
        assert np.linalg.norm(path[:, :2] - corner[:2], axis=1).min() < 0.6
    assert bot.index in (0, 1)  # lap done after 20 m at 2 m/s


def test_wander_stays_near_home() -> None:
    path = walk(Wander(speed=3.0, home_radius=10.0, rng=random.Random(3)), (0, 0, 0),
                world([(0, 0, 0)]), 60.0)
    assert np.linalg.norm(path[:, :2], axis=1).max() < 10.0 + 3.0 * 4.5
    assert len({tuple(np.round(p, 3)) for p in path}) > 100  # it does move


@pytest.mark.parametrize("spec", ["dance", "follow", "follow 1:2", "patrol"])
def test_bad_bot_specs(spec: str) -> None:
    with pytest.raises(BotSpecError):
        make_bot(spec)


def test_bot_specs_and_patrol_errors(tmp_path: Path) -> None:
    assert isinstance(make_bot("follow 1:1:7"), Follow)
    assert isinstance(make_bot("circle 3"), Circle)
    empty = tmp_path / "empty.txt"
    empty.write_text("# nothing\n")
    with pytest.raises(PatrolFileError):
        load_patrol(empty)
    with pytest.raises(PatrolFileError):
        load_patrol(tmp_path / "missing.txt")


def test_keyboard_keys() -> None:
    keys = Keyboard(speed=2.0)
    keys.press(b"w")
    assert keys.steer(0, None, world([(0, 0, 0)]))[0].tolist() == [0.0, 2.0, 0.0]
    keys.press(b"\x1b[D")
    assert keys.steer(0, None, world([(0, 0, 0)]))[0].tolist() == [-2.0, 0.0, 0.0]
    keys.press(b" ")
    assert not keys.steer(0, None, world([(0, 0, 0)]))[0].any()
    keys.press(b"q")
    assert keys.quit.is_set()


def test_map_and_view() -> None:
    frame = world([(0, 0, 0), (10, 0, 0), (0, -10, 0)])
    lines = map_cells(frame, np.zeros(3), scale=1.0, me=ME, columns=40, rows=30)
    assert lines[15][20] == "@" and lines[15][30] == "t" and lines[20][20] == "c"
    summary = {k: 0.0 for k in ("entities", "pdus_per_s", "bytes_per_s", "update_age_mean",
                                "update_age_max", "join_latency", "rtt", "groups", "nacks",
                                "resyncs", "dropped", "rejoins")}
    console = Console(width=100, record=True)
    chat = [ChatLine(0.0, EntityId(1, 1, 2), "target", "hello there")]
    console.print(render(frame, np.zeros(3), 1.0, ME, summary, chat))
    text = console.export_text()
    assert "crate" in text and "[target] hello there" in text and "1:1:3" in text
    assert stats_line(summary).startswith("entities=0 pdus/s=0.0")
