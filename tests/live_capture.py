"""Live captures for the Wireshark tests: ``dumpcap`` on a test namespace's ``lo``.

Not a test module: :func:`capturing` starts dumpcap (all UDP) and waits until it says it
captures, and on leaving makes sure everything sent so far is in the file before it
stops dumpcap. dumpcap writes what the kernel hands it in blocks, late, and drops what is
pending when interrupted, so a marker datagram goes out (to :data:`MARKER_PORT`, which no
DIS dissector reads) until the file holds it, bounded. Every wait is bounded.
"""

from __future__ import annotations

import contextlib
import secrets
import shutil
import signal
import socket
import subprocess
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from netns import NetNamespace

DUMPCAP = shutil.which("dumpcap")
CAPTURE_START_S = 10.0
FLUSH_TIMEOUT_S = 10.0
MARKER_PORT = 3999


def _start(netns: NetNamespace, target: Path) -> subprocess.Popen[str]:
    if DUMPCAP is None:
        pytest.skip("dumpcap is not installed")
    process = netns.popen([DUMPCAP, "-i", "lo", "-P", "-f", "udp", "-w", str(target)],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    started = threading.Event()

    def watch() -> None:
        assert process.stderr is not None
        for line in process.stderr:
            if "Capturing on" in line:
                started.set()

    threading.Thread(target=watch, daemon=True).start()
    if not started.wait(CAPTURE_START_S):
        process.kill()
        process.wait(5)
        pytest.skip("dumpcap did not start capturing in the namespace")
    return process


def _stop(process: subprocess.Popen[str], target: Path) -> None:
    marker = b"dve-capture-flushed-" + secrets.token_hex(8).encode()
    deadline = time.monotonic() + FLUSH_TIMEOUT_S
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
        while time.monotonic() < deadline and marker not in target.read_bytes():
            sock.sendto(marker, ("127.0.0.1", MARKER_PORT))
            time.sleep(0.1)
    process.send_signal(signal.SIGINT)  # dumpcap finishes the file on SIGINT
    try:
        process.wait(10)
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait(5)


@contextlib.contextmanager
def capturing(netns: NetNamespace, target: Path) -> Iterator[Path]:
    """Capture the namespace's UDP traffic into ``target`` (classic pcap) meanwhile.

    Call it from the thread that is inside ``netns`` (the test's), so that the flush
    marker goes out on the namespace's ``lo``."""
    process = _start(netns, target)
    try:
        yield target
    finally:
        _stop(process, target)
