"""One terminal key reader (:class:`dve.client.terminal_input.KeyReader`) behind every
program's keys: the console's avatar keys and q, and a replay's transport keys."""

from __future__ import annotations

import math

import numpy as np

from dve.client.console.keyboard import Keyboard, QuitKeys
from dve.client.sessions.replay_keys import press
from dve.client.terminal_input import Key, KeyReader


def test_the_reader_hands_each_parsed_event_to_its_consumer() -> None:
    seen: list[object] = []
    reader = KeyReader(seen.append)
    reader.feed(b"a\x1b[")  # a read that ends inside an arrow's escape sequence
    reader.feed(b"Cq")
    assert seen == [Key("a"), Key("right"), Key("q")]


def test_console_keys_survive_a_read_split_inside_an_escape_sequence() -> None:
    keys = Keyboard(speed=1.0)
    keys.press(b"\x1b[")
    keys.press(b"D")
    assert np.array_equal(keys.direction, [-1.0, 0.0, 0.0])
    assert not keys.quit.is_set()
    keys.press(b"\x1bOA")  # application cursor mode's up arrow
    assert np.array_equal(keys.direction, [0.0, 1.0, 0.0])
    observer = QuitKeys()
    observer.press(b"\x1b[Aw ")
    assert not observer.quit.is_set()
    observer.press(b"q")
    assert observer.quit.is_set()


class _Replay:
    """What the replay's keys drive, recorded."""

    def __init__(self, speed: float = 1.0) -> None:
        self.position, self.speed = 30.0, speed
        self.calls: list[tuple[str, float]] = []

    def toggle(self) -> None:
        self.calls.append(("toggle", 0.0))

    def seek(self, seconds: float) -> None:
        self.calls.append(("seek", seconds))

    def set_speed(self, factor: float) -> None:
        self.speed = factor
        self.calls.append(("speed", factor))

    def stop(self) -> None:
        self.calls.append(("stop", 0.0))


def _drive(replay: _Replay, data: bytes) -> list[tuple[str, float]]:
    KeyReader(lambda event: press(replay, event)).feed(data)  # type: ignore[arg-type]
    return replay.calls


def test_replay_keys_pause_seek_change_speed_and_quit() -> None:
    assert _drive(_Replay(), b" \x1b[C\x1b[D+-q") == [
        ("toggle", 0.0), ("seek", 40.0), ("seek", 20.0), ("speed", 2.0), ("speed", 1.0),
        ("stop", 0.0)]
    assert _drive(_Replay(600.0), b"++") == [("speed", 1000.0), ("speed", 1000.0)]
    assert _drive(_Replay(0.15), b"-") == [("speed", 0.1)]
    assert _drive(_Replay(math.inf), b"+-x") == []  # as fast as possible stays so
