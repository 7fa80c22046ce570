"""What `dve server` says when it cannot start: a busy port (named, with its flag, found
before the world loads) and a broken world file (one line, like configuration errors)."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

from netns import NetNamespace

SERVER = [sys.executable, "-m", "dve", "server", "--iface", "127.0.0.1"]
FREE = ["--control-port", "3101", "--snapshot-port", "3102", "--metrics-port", "3103"]


def _held(kind: int, port: int) -> socket.socket:
    sock = socket.socket(socket.AF_INET, kind)
    sock.bind(("127.0.0.1", port))
    if kind == socket.SOCK_STREAM:
        sock.listen()
    return sock


@pytest.mark.netns
@pytest.mark.parametrize(("what", "flag", "kind"), [
    ("control", "--control-port", socket.SOCK_DGRAM),
    ("snapshot", "--snapshot-port", socket.SOCK_STREAM),
    ("metrics", "--metrics-port", socket.SOCK_STREAM),
])
def test_a_busy_port_is_named_with_its_flag_before_the_world_loads(
        netns: NetNamespace, tmp_path: Path, what: str, flag: str, kind: int) -> None:
    busy = 3200
    flags = [*FREE]
    flags[flags.index(flag) + 1] = str(busy)
    missing = tmp_path / "no-such-world.toml"  # loading it would fail: it must not be read
    with _held(kind, busy):
        done = netns.run([*SERVER, *flags, "--world", str(missing)], timeout=30)
    assert done.returncode == 1, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr
    assert f"the {what} port 127.0.0.1:{busy} is in use" in lines[0]
    assert lines[0].endswith(f"give {flag} N") and "Errno" not in lines[0]
    assert "(" + "'" not in lines[0]  # no Python tuple


@pytest.mark.netns
@pytest.mark.parametrize(("text", "problem"), [
    (None, "cannot read: No such file or directory"),
    ("bodies = [", "not valid TOML: "),
    ("bodies = 3", "bodies"),
])
def test_world_errors_read_like_configuration_errors(netns: NetNamespace, tmp_path: Path,
                                                     text: str | None, problem: str) -> None:
    world = tmp_path / "w.toml"
    if text is not None:
        world.write_text(text)
    done = netns.run([*SERVER, *FREE, "--world", str(world)], timeout=30)
    assert done.returncode == 2, done.stdout + done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1, done.stderr
    assert lines[0].startswith(f"dve server: world error: {world}: "), lines[0]
    assert problem in lines[0] and "(file)" not in lines[0] and "(syntax)" not in lines[0]


@pytest.mark.netns
def test_a_busy_port_fails_before_the_world_and_physics_are_imported(netns: NetNamespace) -> None:
    """The ports are bound before anything slow is even imported, so a busy port fails the
    start in well under a second (about 0.5 s on the 2-core CI machine, mostly Python and
    numpy starting), not after the world and the metrics stack loaded."""
    probe = ("import socket, sys\n"
             "held = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
             "held.bind(('127.0.0.1', 3200))\n"
             "from dve.server.start import run\n"
             "code = run(None, {'iface': '127.0.0.1', 'control_port': 3200})\n"
             "slow = [m for m in ('dve.server.app', 'dve.sim.physics.step', 'dve.server.metrics',\n"
             "                    'aiohttp', 'dve.sim.physics.worldfile') if m in sys.modules]\n"
             "print(code, slow)\n")
    done = netns.run([sys.executable, "-c", probe], timeout=30)
    assert done.stdout.strip() == "1 []", done.stdout + done.stderr
    assert "the control port 127.0.0.1:3200 is in use" in done.stderr
