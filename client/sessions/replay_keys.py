"""A replay's keys on the terminal: space pauses/resumes, arrows seek ±10 s, + and - change
speed, q quits. Read through the shared key reader (:class:`dve.client.terminal_input.KeyReader`);
this module is only the key map.
"""

from __future__ import annotations

import contextlib
import math
from typing import TYPE_CHECKING

from dve.client.terminal_input import QUIT_KEYS, InputEvent, Key, KeyReader

if TYPE_CHECKING:
    from dve.client.sessions.replay_schedule import Replayer

#: Seconds one arrow key moves the replay.
SEEK_STEP_S = 10.0
#: The speed range the keys stay in (a replay as fast as possible keeps its speed).
MIN_SPEED, MAX_SPEED = 0.1, 1000.0


def press(replayer: Replayer, event: InputEvent) -> None:
    """One key's effect on the replay (the mouse does nothing here)."""
    if not isinstance(event, Key):
        return
    name = event.name
    if name == " ":
        replayer.toggle()
    elif name in ("right", "left"):
        step = SEEK_STEP_S if name == "right" else -SEEK_STEP_S
        replayer.seek(replayer.position + step)
    elif name in ("+", "-") and replayer.speed != math.inf:
        factor = 2.0 if name == "+" else 0.5
        replayer.set_speed(min(MAX_SPEED, max(MIN_SPEED, replayer.speed * factor)))
    elif name in QUIT_KEYS:
        replayer.stop()


def replay_keys(replayer: Replayer) -> contextlib.AbstractContextManager[None]:
    """Read the replay's keys from the terminal on stdin while the ``with`` body runs."""
    return KeyReader(lambda event: press(replayer, event)).attached()
