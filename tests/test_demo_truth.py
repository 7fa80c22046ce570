"""``dve demo`` tells the truth: clients that never joined are named and fail the run, the
countdown waits for every client, stale dashboard figures look stale, the tick rate is
coloured against its target, and the next-step commands are written as dve was invoked."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
from click.testing import CliRunner
from rich.console import Console

from dve.cli_demo import demo_command, invoked_as
from dve.client.demo import main as demo_module
from dve.client.demo.dashboard import (
    DashboardState,
    progress_line,
    rate_style,
    render_dashboard,
)
from dve.client.demo.joins import JoinPhase, JoinWatch, log_size
from dve.client.demo.main import DemoSummary
from dve.client.demo.processes import ChildProcess


class Alive(ChildProcess):
    """A child that reports itself running (or exited) without a process."""

    def __init__(self, name: str, running: bool = True) -> None:
        super().__init__(name, [], Path("/nonexistent") / f"{name}.log")
        self._running = running

    @property
    def running(self) -> bool:  # type: ignore[override]
        return self._running


def joined_line(name: str) -> str:
    return (f"2026-01-01T00:00:00.000Z info    client_joined site=3 name={name!a} "
            "source=127.0.0.1:4000\n")


def test_the_join_watch_names_who_never_joined_and_waits_for_all(tmp_path: Path) -> None:
    log = tmp_path / "server.log"
    log.write_text("2026-01-01T00:00:00.000Z info    started world=default\n")
    clients = [Alive("bot-1"), Alive("tracker"), Alive("viewer")]
    watch = JoinWatch(log, clients, timeout=60.0, started=0.0)
    assert watch.check(1.0) is JoinPhase.WAITING
    with log.open("a") as out:
        out.write(joined_line("bot-1") + joined_line("viewer"))
        out.write("2026-01-01T00:00:00.000Z info    client_joined site=4 name='trac")  # partial
    assert watch.check(2.0) is JoinPhase.WAITING  # the countdown has not begun
    assert watch.missing == ["tracker"]
    assert watch.check(61.0) is JoinPhase.FAILED  # the join time-out ends the wait
    with log.open("a") as out:
        out.write("ker' source=127.0.0.1:4001\n")
    assert watch.check(62.0) is JoinPhase.CONNECTED and watch.missing == []


def test_a_client_that_exits_before_joining_ends_the_wait_at_once(tmp_path: Path) -> None:
    log = tmp_path / "server.log"
    log.write_text(joined_line("bot-1"))
    watch = JoinWatch(log, [Alive("bot-1"), Alive("haptic", running=False)], 60.0, 0.0)
    assert watch.check(1.0) is JoinPhase.FAILED and watch.missing == ["haptic"]


def test_a_missing_client_is_named_and_the_demo_exits_1(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    def fake_run(options, show, environ, program):
        summary = DemoSummary(options.out, expected_clients=3, program=program)
        summary.note({"clients": 2.0})
        summary.never_connected = ["tracker"]
        return summary

    monkeypatch.setattr(demo_module, "run_demo", fake_run)
    result = CliRunner().invoke(demo_command, ["--out", str(tmp_path)])
    assert result.exit_code == 1, result.output
    assert "never connected: tracker" in result.output
    assert "Error: never connected: tracker; see" in result.output


def test_the_summary_writes_next_steps_as_dve_was_invoked(tmp_path: Path) -> None:
    recording = tmp_path / "session.dvr"
    recording.write_bytes(b"x" * 2048)
    summary = DemoSummary(tmp_path, recording=recording, session_port=4000,
                          program=".venv/bin/dve")
    steps = next(line for line in summary.lines() if line.startswith("replay it"))
    assert steps.startswith(f"replay it: .venv/bin/dve replay {recording}")
    assert ".venv/bin/dve client --port 4000" in steps
    assert f".venv/bin/dve view --replay {recording}" in steps
    assert " dve " not in steps.replace(".venv/bin/dve", "")


def test_invoked_as_is_argv0_or_python_dash_m(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "argv", [".venv/bin/dve", "demo"])
    assert invoked_as() == ".venv/bin/dve"
    monkeypatch.setattr(sys, "argv", ["/x/dve/__main__.py", "demo"])
    assert invoked_as().endswith(" -m dve")


def render_text(state: DashboardState) -> str:
    console = Console(width=160, record=True, color_system="truecolor")
    console.print(render_dashboard(state))
    return console.export_text(styles=True)


STATS = {"tick_rate": 59.5, "tick_hz": 60.0, "tick_p50_ms": 1.0, "tick_p99_ms": 3.0,
         "entities": 57, "clients": 2}


def test_stale_figures_are_dimmed_and_show_their_age() -> None:
    state = DashboardState(None, None, stats=dict(STATS), stats_at=10.0, now=10.0)
    fresh = render_text(state)
    assert "stale" not in fresh and "59.5 of 60 Hz" in fresh
    assert "stale" not in progress_line(state)
    state.now = 17.0  # the queries since 10.0 went unanswered
    stale = render_text(state)
    assert "dve status: stale, 7 s old" in stale
    assert "\x1b[2" in stale.split("tick p50")[1].split("\n")[0]  # dimmed (SGR 2)
    assert " stale=7s " in progress_line(state)
    assert "tick_rate=59.5/60Hz" in progress_line(state)


def test_the_tick_rate_is_coloured_against_its_target() -> None:
    assert rate_style(59.0, 60.0) == "green"
    assert rate_style(40.0, 60.0) == "yellow"
    assert rate_style(5.0, 60.0) == "red"
    slow = DashboardState(None, None, stats={**STATS, "tick_rate": 5.0}, stats_at=1.0, now=1.0)
    text = render_text(slow)
    assert "5.0 of 60 Hz" in text
    assert "\x1b[31m5.0 of 60 Hz" in text or "\x1b[91m5.0 of 60 Hz" in text  # red


def test_the_server_logs_each_admitted_client_by_name_as_the_watch_reads_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from test_admission import HOME, Harness

    from dve.protocol.logs import RateLimitedLog, configure
    from dve.server.control import ControlHandler

    log_path = tmp_path / "server.log"
    with log_path.open("w") as out:
        with monkeypatch.context() as patch:
            patch.setattr(sys, "stderr", out)  # the server logs to its stderr
            log = configure(False, "info", name="dve.test_demo_truth")
        harness = Harness()
        harness.handler = ControlHandler(harness.server, RateLimitedLog(log), 0.0)
        watch = JoinWatch(log_path, [Alive("bot-1"), Alive("tracker")], 60.0, 0.0)
        harness.join(harness.client("tracker"), HOME, 0.0)
        assert watch.check(1.0) is JoinPhase.WAITING and watch.missing == ["bot-1"]
        harness.join(harness.client("bot-1"), (HOME[0], HOME[1] + 1), 0.1)
        harness.join(harness.client("evil'\nname"), (HOME[0], HOME[1] + 2), 0.2)
        assert watch.check(2.0) is JoinPhase.CONNECTED
    lines = log_path.read_text().splitlines()
    assert len(lines) == 3 and all(" client_joined " in line for line in lines)
    assert "name='evil\\'\\nname'" in lines[2] or 'name="evil\'\\nname"' in lines[2]


def test_the_process_table_says_which_clients_are_not_connected_yet() -> None:
    state = DashboardState(None, None, children=[Alive("bot-1"), Alive("tracker")],
                           joined={"bot-1"})
    lines = render_text(state).splitlines()
    assert "running, not connected yet" in next(line for line in lines if "tracker" in line)
    assert "not connected" not in next(line for line in lines if "bot-1" in line)


def test_an_earlier_run_in_the_same_folder_does_not_count(tmp_path: Path) -> None:
    log = tmp_path / "server.log"
    log.write_text(joined_line("tracker"))  # the last run's server, appended to
    watch = JoinWatch(log, [Alive("tracker")], 60.0, 0.0, log_size(log))
    assert watch.check(1.0) is JoinPhase.WAITING
    with log.open("a") as out:
        out.write(joined_line("tracker"))
    assert watch.check(2.0) is JoinPhase.CONNECTED
