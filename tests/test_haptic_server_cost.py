"""What a haptic client costs: the servo's real-time priority is opt-in, and the server
handles a HapticState by noting the pose (one coupling write per tick, whatever the rate)."""

from __future__ import annotations

import os

import numpy as np
import pytest
from click.testing import CliRunner

from dve.cli import cli
from dve.client.devices import haptic_main as haptic_app
from dve.client.devices.haptic import HapticLoop, HapticSettings
from dve.client.devices.haptic_drivers import VirtualDevice
from dve.client.devices.servo import ServoLoop
from dve.protocol.extension import HapticStatePdu
from dve.server.app import Server, load_server_world
from dve.server.config import ServerSettings
from dve.server.pipeline import run_tick
from dve.sim.haptics.device import DEVICES
from dve.sim.physics.coupling import table as coupling_table


@pytest.fixture
def fifo_calls(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """Record every SCHED_FIFO request instead of making it."""
    calls: list[int] = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: calls.append(policy),
                        raising=False)
    return calls


def _run_once(loop: ServoLoop) -> None:
    loop.tick = lambda now: loop._stop.set()
    loop._run()


def test_the_servo_asks_for_sched_fifo_only_when_told(fifo_calls: list[int]) -> None:
    _run_once(ServoLoop(lambda now: None))
    settings = HapticSettings()
    assert not settings.realtime
    default = HapticLoop(VirtualDevice(lambda t: (0.0, 0.0, 1.0)), None, DEVICES["touch"],
                         settings).servo
    _run_once(default)
    assert fifo_calls == [] and not default.realtime
    asked = HapticLoop(VirtualDevice(lambda t: (0.0, 0.0, 1.0)), None, DEVICES["touch"],
                       HapticSettings(realtime=True)).servo
    _run_once(asked)
    assert fifo_calls == [os.SCHED_FIFO] and asked.realtime


def test_dve_haptic_realtime_flag_is_documented_and_passed_on(
        monkeypatch: pytest.MonkeyPatch) -> None:
    seen: list[bool] = []
    monkeypatch.setattr(haptic_app, "run_haptic_app",
                        lambda options, out: seen.append(options.settings.realtime) or {})
    runner = CliRunner()
    help_text = runner.invoke(cli, ["haptic", "--help"]).output
    assert "--realtime" in help_text and "SCHED_FIFO" in help_text
    assert runner.invoke(cli, ["haptic", "--duration", "1"]).exit_code == 0
    assert runner.invoke(cli, ["haptic", "--duration", "1", "--realtime"]).exit_code == 0
    assert seen == [False, True]


def test_haptic_states_between_ticks_cost_one_coupling_write_the_latest_pose() -> None:
    loaded, world_hash = load_server_world(None)
    server = Server(ServerSettings(), loaded, world_hash)
    welcome = server.clients.join(1, "h", ("127.0.0.1", 9), True, True, 0.0)
    session = server.sessions.get(welcome.session_token)

    def send(x: float) -> None:
        server.haptic_state(session, HapticStatePdu(
            entity_id=welcome.avatar, tool_position=(x, 0.0, 2.0),
            tool_orientation=(0.0, 0.0, 0.0, 2.0), tool_velocity=(0, 0, 0),
            commanded_force=(0, 0, 0), timestamp=x))

    send(1.0)
    coupled = coupling_table(server.world)
    assert coupled.body.tolist() == [server.haptics.tools[session.token].body]
    run_tick(server)
    assert coupled.target_position[0].tolist() == [1.0, 0.0, 2.0]
    for x in (1.5, 2.0, 2.5):  # 100 Hz against a 60 Hz tick: poses arrive faster
        send(x)
    assert coupled.target_position[0].tolist() == [1.0, 0.0, 2.0]  # noted, not yet applied
    run_tick(server)
    assert coupled.target_position[0].tolist() == [2.5, 0.0, 2.0]
    assert np.allclose(coupled.target_orientation[0], [0.0, 0.0, 0.0, 1.0])  # normalised
    server.clients.leave(session, "left", 1.0)
    assert not server.haptics.tools and not server.haptics.pending
