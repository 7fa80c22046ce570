"""What the client commands print: `dve tracker` and `dve haptic` say they joined, report
every few seconds and end with their summary on Ctrl-C as on --duration; `dve client --quiet`
prints its final line on Ctrl-C; usage errors exit 2."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import pytest
from click.testing import CliRunner

from dve.cli import cli
from dve.client.devices.status_lines import STATUS_INTERVAL_S

from netns import NetNamespace
from test_server_support import run_server

DVE = [sys.executable, "-m", "dve"]
JOIN = ["--join-timeout", "10"]
#: Joining (a loaded machine), a first status line, and some slack.
STATUS_WAIT_S = 15.0 + STATUS_INTERVAL_S


class Lines:
    """A child's stdout lines as they come (a reader thread)."""

    def __init__(self, process: subprocess.Popen[str]) -> None:
        self.process = process
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        for line in self.process.stdout:
            self.lines.append(line.rstrip("\n"))

    def wait_for(self, words: str, timeout: float) -> str:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = [line for line in self.lines if words in line]
            if found:
                return found[0]
            if self.process.poll() is not None and not self._thread.is_alive():
                break
            time.sleep(0.1)
        raise AssertionError(f"no line with {words!r} in {self.lines}")

    def interrupted(self, timeout: float = 15.0) -> tuple[int, list[str]]:
        """SIGINT, as Ctrl-C sends it; the exit code and every line."""
        self.process.send_signal(signal.SIGINT)
        code = self.process.wait(timeout)
        self._thread.join(5)
        return code, self.lines


@contextmanager
def started(netns: NetNamespace, *argv: str) -> Iterator[Lines]:
    process = netns.popen([*DVE, *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                          stdin=subprocess.DEVNULL, text=True)
    try:
        yield Lines(process)
    finally:
        if process.poll() is None:
            process.kill()
        process.wait(10)


@pytest.mark.netns
def test_tracker_haptic_and_quiet_client_report_and_sum_up_on_ctrl_c(netns: NetNamespace
                                                                     ) -> None:
    with run_server(netns), \
            started(netns, "tracker", *JOIN) as tracker, \
            started(netns, "haptic", *JOIN) as haptic, \
            started(netns, "client", "--quiet", *JOIN) as observer:
        assert tracker.wait_for("joined 127.0.0.1:3001 as avatar ", STATUS_WAIT_S)
        assert haptic.wait_for("joined 127.0.0.1:3001 as avatar ", STATUS_WAIT_S)
        assert tracker.wait_for("TrackerState PDUs published", STATUS_WAIT_S)
        assert haptic.wait_for("HapticState PDUs published", STATUS_WAIT_S)
        observer.wait_for("entities=", STATUS_WAIT_S)  # its periodic stats line
        for child, summary in ((tracker, "published="), (haptic, "servo_hz="),
                               (observer, "final ")):
            code, lines = child.interrupted()
            assert code == 0, lines
            assert any(summary in line for line in lines), lines


@pytest.mark.netns
def test_tracker_quiet_prints_no_status_lines(netns: NetNamespace) -> None:
    with run_server(netns):
        done = netns.run([*DVE, "tracker", "--quiet", "--duration", str(STATUS_INTERVAL_S + 1),
                          *JOIN], timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "joined 127.0.0.1:3001" in done.stdout and "published=" in done.stdout
    assert "TrackerState PDUs published" not in done.stdout


@pytest.mark.netns
def test_an_unknown_crate_is_a_usage_error_that_lists_the_crates(netns: NetNamespace) -> None:
    with run_server(netns):
        done = netns.run([*DVE, "haptic", "--crate", "nope", "--duration", "1", *JOIN],
                         timeout=60)
    assert done.returncode == 2, done.stdout + done.stderr
    assert "no crate 'nope' in the world: crate-" in done.stderr, done.stderr
    assert "Traceback" not in done.stderr


@pytest.mark.parametrize("argv", [
    ["tracker", "--source", "bvh"],
    ["tracker", "--source", "deepmimic"],
    ["tracker", "--source", "udp", "not-a-port"],
])
def test_tracker_source_without_its_argument_is_a_usage_error(argv: list[str]) -> None:
    result = CliRunner().invoke(cli, argv)
    assert result.exit_code == 2, result.output
    assert "needs" in result.output or "is not 1..65535" in result.output


def test_q_is_the_quit_key_of_every_client() -> None:
    from dve.client.console.keyboard import Keyboard, QuitKeys

    for keys in (QuitKeys(), Keyboard()):
        keys.press(b"x")
        assert not keys.quit.is_set()
        keys.press(b"q")
        assert keys.quit.is_set()


@pytest.mark.netns
@pytest.mark.parametrize("who", [["--avatar", "--bot", "wander"], []], ids=["bot", "observer"])
def test_q_on_the_terminal_quits_a_bot_client_and_an_observer(netns: NetNamespace,
                                                             who: list[str]) -> None:
    import os
    import pty

    master, slave = pty.openpty()
    shown = bytearray()
    with run_server(netns):
        process = netns.popen([*DVE, "client", *who, *JOIN], stdin=slave, stdout=slave,
                              stderr=slave, preexec_fn=_own_terminal)
        os.close(slave)
        reader = threading.Thread(target=_drain, args=(master, shown), daemon=True)
        reader.start()
        try:
            deadline = time.monotonic() + STATUS_WAIT_S
            while b"top-down" not in shown and time.monotonic() < deadline:
                time.sleep(0.2)  # the live view is up: joined, keys attached
            assert b"top-down" in shown, bytes(shown[-2000:])
            os.write(master, b"q")
            assert process.wait(30) == 0, bytes(shown[-2000:])
        finally:
            if process.poll() is None:
                process.kill()
                process.wait(10)
            reader.join(5)
            os.close(master)


def _own_terminal() -> None:
    """In the child: a session of its own whose controlling terminal is the pty on stdin,
    as a shell gives a command it runs in the foreground."""
    import fcntl
    import os
    import termios

    os.setsid()
    fcntl.ioctl(0, termios.TIOCSCTTY, 0)


def _drain(fd: int, into: bytearray) -> None:
    """Read a pty's output until the child's side closes (so the child never blocks)."""
    import os

    while True:
        try:
            data = os.read(fd, 65536)
        except OSError:
            return
        if not data:
            return
        into += data
