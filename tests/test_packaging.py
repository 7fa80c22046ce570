"""A regular (non-editable) install has the same package layout as the editable one."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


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
