"""The terminal-driven haptic device: key and SGR mouse bytes into events, events into tool
motion, the glide the servo sees (across the fork), and a terminal restored afterwards (on
a pseudo-terminal, so no real tty is needed)."""

from __future__ import annotations

import asyncio
import itertools
import os
import select
import termios
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from dve.client.devices.haptic import HapticLoop, HapticSettings, device_profile
from dve.client.devices.haptic_keyboard import ROW_ASPECT, TerminalDevice, ToolControl
from dve.client.devices.servo_process import ServoProcess
from dve.client.terminal_input import (
    MOUSE_OFF,
    MOUSE_ON,
    Key,
    Mouse,
    TerminalParser,
    terminal_input,
)

STREAM = (b"w\x1b[A\x1b[B\x1bOC\x1b[D\x1b[5~\x1b[6~\x1b[1;5ARf "
          b"\x1b[<0;10;5M\x1b[<32;14;4M\x1b[<0;14;4m\x1b[<64;1;1M\x1b[<65;1;1M"
          b"\x1b[<2;3;3M\x1b[<2;3;3mq")
EVENTS = [Key("w"), Key("up"), Key("down"), Key("right"), Key("left"), Key("pageup"),
          Key("pagedown"), Key("up"), Key("R"), Key("f"), Key(" "),
          Mouse(0, 10, 5, True, False), Mouse(0, 14, 4, True, True), Mouse(0, 14, 4, False, False),
          Mouse(64, 1, 1, True, False), Mouse(65, 1, 1, True, False),
          Mouse(2, 3, 3, True, False), Mouse(2, 3, 3, False, False), Key("q")]


def test_keys_and_sgr_mouse_reports_parse() -> None:
    parser = TerminalParser()
    assert parser.feed(STREAM) == EVENTS
    assert parser.unknown == 0
    assert parser.feed(b"\x1b[<4;2;2M") == [Mouse(0, 2, 2, True, False)]  # shift dropped
    assert parser.feed(b"\x1b[99z\x1b[2~x") == [Key("x")]  # unknown sequences are counted
    assert parser.unknown == 2
    assert parser.feed(b"\x1b[" + b"1" * 40) == [] and parser.unknown == 3  # noise dropped
    assert parser.feed(b"\x1bx") == [Key("escape"), Key("x")]


@given(st.lists(st.integers(0, len(STREAM)), max_size=8))
def test_a_read_may_end_anywhere(cuts: list[int]) -> None:
    parser = TerminalParser()
    bounds = [0, *sorted(cuts), len(STREAM)]
    events = [e for a, b in itertools.pairwise(bounds) for e in parser.feed(STREAM[a:b])]
    assert events == EVENTS


def test_keys_and_mouse_move_the_target() -> None:
    control = ToolControl((1.0, 2.0, 0.5), step=0.01, drag_scale=0.005, reach=0.05)
    for event in TerminalParser().feed(b"dd\x1b[AR\x1b[6~\x1b[6~"):
        control.apply(event)
    assert np.allclose(control.target, (1.02, 2.01, 0.49))
    for event in TerminalParser().feed(b"\x1b[<0;10;10M\x1b[<32;12;9M\x1b[<0;12;9m"
                                       b"\x1b[<32;20;20M"):  # motion after release: ignored
        control.apply(event)
    assert np.allclose(control.target, (1.02 + 2 * 0.005, 2.01 + ROW_ASPECT * 0.005, 0.49))
    for event in TerminalParser().feed(b"\x1b[<64;1;1M" + b"d" * 20):
        control.apply(event)
    assert np.allclose(control.target, (1.05, 2.01 + ROW_ASPECT * 0.005, 0.50))  # reach
    assert not control.button and not control.quit
    for event in TerminalParser().feed(b" "):
        control.apply(event)
    assert control.button
    for event in TerminalParser().feed(b"\x1b[<2;1;1m"):  # the right button's release
        control.apply(event)
    assert not control.button
    for event in TerminalParser().feed(b"\x1b[<2;1;1Mq"):  # pressed again, and quit
        control.apply(event)
    assert control.button and control.quit


def test_the_tool_glides_to_the_target_at_its_speed() -> None:
    device = TerminalDevice((0.0, 0.0, 1.0), max_speed=0.5, step=0.1)
    assert device.read(0.0).position == (0.0, 0.0, 1.0)
    device.feed(b"ddd ")  # 0.3 m east and the button
    first = device.read(0.1)
    assert first.position == pytest.approx((0.05, 0.0, 1.0))  # 0.5 m/s for 0.1 s
    assert first.velocity == pytest.approx((0.5, 0.0, 0.0)) and first.buttons == (True,)
    assert device.read(1.0).position == pytest.approx((0.3, 0.0, 1.0))
    assert device.read(1.1).velocity == pytest.approx((0.0, 0.0, 0.0))
    assert not device.quit.is_set()
    device.feed(b"q")
    assert device.quit.is_set()


def test_keys_fed_here_move_the_tool_in_the_servo_process() -> None:
    device = TerminalDevice((0.0, 0.0, 1.0), max_speed=1.0, step=0.05)
    settings = HapticSettings(servo_rate=500.0)
    servo = ServoProcess(lambda: HapticLoop(device, None, device_profile("touch"), settings), 0)
    servo.start()
    try:
        device.feed(b"\x1b[C\x1b[C\x1b[A")  # east twice, north once
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            sample = servo.latest()
            if sample is not None and np.allclose(sample.tool.position, (0.1, 0.05, 1.0)):
                break
            time.sleep(0.01)
        assert sample is not None
        assert np.allclose(sample.tool.position, (0.1, 0.05, 1.0))
    finally:
        stats = servo.stop()
    assert stats.ticks > 0


async def test_the_terminal_is_restored_whatever_happens() -> None:
    master, slave = os.openpty()
    try:
        before = termios.tcgetattr(slave)
        device = TerminalDevice((0.0, 0.0, 0.0), step=0.1)
        with pytest.raises(RuntimeError, match="boom"), terminal_input(slave, device.feed):
            during = termios.tcgetattr(slave)
            assert not during[3] & termios.ICANON and not during[3] & termios.ECHO
            os.write(master, b"d\x1b[<64;1;1M")  # typed on the terminal: a key, a wheel notch
            deadline = time.monotonic() + 5.0
            while not np.allclose(device.control.target, (0.1, 0.0, 0.1)):
                assert time.monotonic() < deadline, device.control.target
                await asyncio.sleep(0.01)
            raise RuntimeError("boom")
        assert termios.tcgetattr(slave) == before
        written = b""
        while select.select([master], [], [], 1.0)[0] and not written.endswith(MOUSE_OFF):
            written += os.read(master, 1024)
        assert written == MOUSE_ON + MOUSE_OFF
    finally:
        os.close(master)
        os.close(slave)
