"""``dve demo``'s parts: the stop ladder on real ``dve server`` processes (a clean SIGINT
exit; a stopped process killed within the bound), the failure path when the server cannot
start, and the summary's verdicts."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dve.client.demo.main import DemoError, DemoPorts, DemoSummary
from dve.client.demo.processes import KILL_WAIT_S, ChildProcess, stop_children
from dve.client.status import StatusUnavailable, query_status

from netns import NetNamespace


def server_child(tmp_path: Path, name: str) -> ChildProcess:
    ports = DemoPorts.pick()
    return ChildProcess(name, ["server", "--port", str(ports.multicast), "--control-port",
                               str(ports.control), "--snapshot-port", str(ports.snapshot),
                               "--metrics-port", "0"], tmp_path / f"{name}.log", joins=False)


def wait_until_answering(child: ChildProcess) -> None:
    port = int(child.argv[child.argv.index("--control-port") + 1])
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        assert child.running, child.log_tail()
        try:
            query_status(("127.0.0.1", port), 1.0)
            return
        except (StatusUnavailable, OSError):
            continue
    raise AssertionError(f"{child.name} never answered: {child.log_tail()}")


def test_the_ladder_stops_a_server_cleanly_and_kills_one_that_ignores_it(
        netns: NetNamespace, tmp_path: Path) -> None:
    polite, frozen = server_child(tmp_path, "polite"), server_child(tmp_path, "frozen")
    for child in (polite, frozen):
        child.start(dict(os.environ))
    try:
        wait_until_answering(polite)
        wait_until_answering(frozen)
        assert frozen.pid is not None
        os.kill(frozen.pid, signal.SIGSTOP)  # queues SIGINT and SIGTERM; only SIGKILL acts
        started = time.monotonic()
        stop_children([polite, frozen], interrupt_wait=5.0, terminate_wait=1.0)
        took = time.monotonic() - started
    finally:
        for child in (polite, frozen):
            child.kill_group()
    assert polite.outcome() == "ok" and not polite.failed, polite.log_tail()
    assert frozen.failed and frozen.outcome() == "killed (did not stop in time)"
    assert took < 5.0 + 1.0 + KILL_WAIT_S + 1.0
    assert "stopped" in polite.log_path.read_text()


def test_a_server_that_cannot_start_fails_the_demo_with_one_line(netns: NetNamespace,
                                                                tmp_path: Path) -> None:
    result = netns.run([sys.executable, "-m", "dve", "demo", "--duration", "5", "--out",
                        str(tmp_path)], env={**os.environ, "DVE_TICK_HZ": "fast"},
                       timeout=60, stdin=subprocess.DEVNULL)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "the server exited (exit 2)" in result.stderr
    assert "DVE_TICK_HZ" in result.stderr and "Traceback" not in result.stderr
    assert not list((tmp_path / "logs").glob("bot-*.log"))  # no client was started


def test_the_summary_says_whether_pdus_flowed(tmp_path: Path) -> None:
    summary = DemoSummary(tmp_path, expected_clients=3)
    summary.note({"clients": 2.0, "entities": 50.0, "pdus_out_per_s": 80.0})
    summary.note({"clients": 3.0, "entities": 48.0, "pdus_out_per_s": 20.0})
    lines = summary.lines()
    assert "clients connected: 3 of 3" in lines[1]
    assert lines[2].startswith("PDUs flowing: no")  # the observer received nothing
    summary.observed_pdus = 10
    assert summary.lines()[2].startswith("PDUs flowing: yes, server out 80/s")


def test_a_viewer_port_in_use_is_refused_before_anything_starts() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(DemoError, match=f"port {port} is in use.*--http-port"):
            DemoPorts.pick(port)
    ports = DemoPorts.pick(0)
    assert ports.viewer_url == f"http://127.0.0.1:{ports.http}/" and ports.http > 0
