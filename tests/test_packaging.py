"""A regular (non-editable) install has the same package layout as the editable one, and
the dependencies only some commands need are extras that a command asks for by name."""

from __future__ import annotations

import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
#: Run ``dve ARGS`` with the named modules made unimportable (None in sys.modules).
WITHOUT = """
import sys
for name in sys.argv[1].split(","):
    sys.modules[name] = None
sys.argv = ["dve", *sys.argv[2:]]
from dve.cli import main
main()
"""


def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _without(modules: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", WITHOUT, modules, *args],
                          capture_output=True, text=True, timeout=120)


def test_wheel_maps_top_level_folders_into_the_dve_package(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr
    (wheel,) = tmp_path.glob("dve-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for module in (
        "dve/__init__.py",
        "dve/__main__.py",
        "dve/cli.py",
        "dve/protocol/codec.py",
        "dve/protocol/transport.py",
        "dve/sim/__init__.py",
        "dve/sim/data/default_world.toml",
        "dve/server/__init__.py",
        "dve/client/__init__.py",
        "dve/interest_mgmt/__init__.py",
    ):
        assert module in names, module
    assert not any(name.startswith(("protocol/", "sim/", "tests/")) for name in names)
    entry_points = next(n for n in names if n.endswith("entry_points.txt"))
    assert "dve = dve.cli:main" in zipfile.ZipFile(wheel).read(entry_points).decode()


def test_python_dash_m_dve_runs() -> None:
    done = subprocess.run(
        [sys.executable, "-m", "dve", "--version"], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0
    assert done.stdout.startswith("dve, version ")


def test_only_the_core_is_mandatory_and_all_and_test_bring_every_extra() -> None:
    project = _pyproject()["project"]
    names = {d.split(">")[0].split(";")[0].strip() for d in project["dependencies"]}
    assert not names & {"scipy", "matplotlib", "psutil", "asyncio-dgram"}
    assert "aiohttp" in names  # the server's /metrics endpoint, not only the viewer
    extras = project["optional-dependencies"]
    assert extras["haptics"] == ["scipy>=1.11"]
    assert {d.split(">")[0] for d in extras["loadtest"]} == {"psutil", "matplotlib"}
    assert extras["plots"] == ["matplotlib>=3.8"]
    assert extras["all"] == ["dve[haptics,loadtest,plots]"]
    assert "dve[all]" in extras["test"]
    readme = (ROOT / "README.md").read_text()
    assert ".venv/bin/pip install -e '.[all]'" in readme


@pytest.mark.parametrize(("missing", "args", "extra"), [
    ("psutil", ["loadtest", "--quiet"], "loadtest"),
    ("matplotlib", ["loadtest", "--quiet"], "loadtest"),
    ("scipy", ["haptic", "--duration", "1"], "haptics"),
    ("scipy", ["view", "--duration", "1"], "haptics"),
])
def test_a_missing_extra_is_one_line_naming_it(missing: str, args: list[str],
                                               extra: str) -> None:
    done = _without(missing, *args)
    assert done.returncode == 1, done.stderr
    assert done.stderr == (f"dve {args[0]}: this command needs the [{extra}] extra: "
                           f"pip install 'dve[{extra}]'\n")


def test_inspect_plot_without_matplotlib_names_the_plots_extra(tmp_path: Path) -> None:
    from dve.protocol.codec import encode
    from dve.protocol.pcap import write_pcap
    from dve.protocol.pdus_simman import CommentPdu

    capture = tmp_path / "one.pcap"
    capture.write_bytes(write_pcap([(1.0, encode(CommentPdu()))]))
    done = _without("matplotlib", "inspect", str(capture), "--plot", str(tmp_path / "p.png"))
    assert done.returncode == 1, done.stderr
    assert done.stderr.endswith("dve inspect: this command needs the [plots] extra: "
                                "pip install 'dve[plots]'\n")


def test_the_server_and_the_plain_clients_need_no_extra() -> None:
    imports = ("import sys\nfor n in ('scipy', 'matplotlib', 'psutil'): sys.modules[n] = None\n"
               "import dve.server.daemon, dve.client.console.main, dve.client.console.bots, "
               "dve.client.devices.tracker_main, dve.client.sessions.record, "
               "dve.client.sessions.replay, "
               "dve.client.demo.main")
    done = subprocess.run([sys.executable, "-c", imports], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
