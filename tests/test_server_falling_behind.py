"""A real server that cannot keep its tick rate says so in its log, naming the stage."""

from __future__ import annotations

import re
import time

import pytest

from dve.server.tick_watch import STAGES

from test_server_support import run_server

pytestmark = pytest.mark.netns

WAIT_S = 20.0


def test_a_server_below_its_tick_rate_logs_the_stage_that_took_the_time(netns) -> None:
    # 1,000 Hz leaves 1 ms a tick: the default world's tick takes longer on any machine
    with run_server(netns, "--tick-hz", "1000") as server:
        deadline = time.monotonic() + WAIT_S
        while "tick_falling_behind" not in server.log() and time.monotonic() < deadline:
            time.sleep(0.25)
        log = server.log()
    lines = [line for line in log.splitlines() if "tick_falling_behind" in line]
    assert len(lines) == 1, log[-2000:]  # rate-limited: one line per 30 s
    line = lines[0]
    assert " warning " in line
    rate = float(re.search(r"tick_rate=([\d.]+)", line).group(1))
    assert rate < 900.0 and "target_hz=1000.0" in line
    stage = re.search(r"stage=(\w+)", line).group(1)
    assert stage in (*STAGES, "other")
    assert all(f"{name}_ms=" in line for name in STAGES)
