"""A newcomer's first run, following the README literally: a copy of the checkout, the
set-up section's install command in it (a fresh venv, one install), then the README's
``dve demo`` with ``--duration 10`` in a private network namespace (its viewer URL serves
the page meanwhile), then the replay its summary prints, at 5x. Both exit 0; the summary
shows every client connected and PDUs flowing, and the replay re-sends the recorded
datagrams.

Slow (a whole install); the install runs outside the namespace, which has no network."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from netns import NetNamespace

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
INSTALL_TIMEOUT_S = 900
DEMO_S = 10
#: Fetch a URL, retrying while the viewer's page server comes up (run with the venv's python).
FETCH = """
import sys, time, urllib.request
for attempt in range(120):
    try:
        print(urllib.request.urlopen(sys.argv[1], timeout=5).read().decode()); break
    except OSError:
        time.sleep(0.5)
"""
_NOT_THE_CHECKOUT = shutil.ignore_patterns(".git", ".venv", "build", "dist", "*.egg-info",
                                           "__pycache__", ".*_cache", ".hypothesis",
                                           "dve-demo-*")


def readme_setup_commands() -> list[str]:
    """The lines of the first shell block of the README's set-up section, comments cut."""
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Set-up on a fresh machine", 1)[1].split("\n## ", 1)[0]
    block = section.split("```sh\n", 1)[1].split("```", 1)[0]
    return [line.split("#", 1)[0].strip() for line in block.splitlines() if line.strip()]


def test_readme_install_then_demo(netns_outside: NetNamespace, tmp_path: Path) -> None:
    install, demo = readme_setup_commands()
    assert "pip install" in install and shlex.split(demo)[-1] == "demo"
    checkout = tmp_path / "dve"
    shutil.copytree(ROOT, checkout, ignore=_NOT_THE_CHECKOUT)
    installed = subprocess.run(["bash", "-c", install], cwd=checkout, capture_output=True,
                               text=True, timeout=INSTALL_TIMEOUT_S)
    assert installed.returncode == 0, installed.stdout[-3000:] + installed.stderr[-3000:]

    out = tmp_path / "demo"
    python = str(checkout / ".venv" / "bin" / "python")
    demo_run = netns_outside.popen([*shlex.split(demo), "--duration", str(DEMO_S), "--out",
                                    str(out)], cwd=checkout, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    page = ""
    try:
        assert demo_run.stdout is not None
        lines: list[str] = []
        url = None
        for line in demo_run.stdout:
            lines.append(line)
            url = url or re.search(r"the viewer is at (http://\S+)", line)
            if url and re.match(r"all \d+ clients connected after", line):
                # every client (the viewer too) has joined: its page must be served now
                page = netns_outside.run([python, "-c", FETCH, url[1]], timeout=90).stdout
        demo_run.wait(timeout=DEMO_S + 150)
    finally:
        if demo_run.poll() is None:
            demo_run.kill()
    shown = "".join(lines)
    assert demo_run.returncode == 0, shown[-4000:]
    assert "<html" in page and "</html>" in page, (out / "logs" / "viewer.log").read_text()
    connected = re.search(r"^clients connected: (\d+) of (\d+)", shown, re.MULTILINE)
    assert connected and int(connected[1]) == int(connected[2]) >= 8, shown[-4000:]
    flowing = re.search(r"^PDUs flowing: yes, server out (\d+)/s.* received (\d+) PDUs",
                        shown, re.MULTILINE)
    assert flowing and int(flowing[1]) > 0 and int(flowing[2]) > 0, shown[-4000:]
    assert "Traceback" not in shown
    assert (out / "logs" / "server.log").read_text().count(" error ") == 0

    replay = re.search(r"^replay it: (\S*dve replay \S+)", shown, re.MULTILINE)
    assert replay, shown[-4000:]
    argv = [str(checkout / ".venv" / "bin" / "dve"), *shlex.split(replay[1])[1:]]
    replayed = netns_outside.run([*argv, "--speed", "5", "--quiet"], cwd=checkout,
                                 timeout=120, stdin=subprocess.DEVNULL)
    assert replayed.returncode == 0, replayed.stdout + replayed.stderr
    count = re.search(r"replayed (\d+) datagrams, (\d+) PDUs .* at 5x", replayed.stdout)
    assert count and int(count[1]) > 0 and int(count[2]) > 0, replayed.stdout
