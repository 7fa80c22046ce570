"""The ``physics_backend`` server setting: parsing and precedence, ``auto``'s calibration,
the fallback to numpy from an OpenCL device that cannot run, and a real server on OpenCL."""

from __future__ import annotations

import itertools
import logging
import os
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from dve.protocol.logs import EventLog
from dve.server.config import ConfigError, ServerSettings, load_settings
from dve.server.daemon import log_physics_backend
from dve.sim import load_default_world
from dve.sim.errors import BackendError
from dve.sim.physics import backend as backend_module
from dve.sim.physics.backend import BackendChoice, NumpyBackend, choose_backend

from netns import NetNamespace

DT = 1 / 60


# ---------------------------------------------------------------------- settings
def test_default_is_the_numpy_reference() -> None:
    assert ServerSettings().physics_backend == "numpy"


def test_toml_then_env_then_flag(tmp_path: Path) -> None:
    toml = tmp_path / "dve.toml"
    toml.write_text('physics_backend = "opencl"\n')
    assert load_settings(toml, {}).physics_backend == "opencl"
    env = {"DVE_PHYSICS_BACKEND": "auto"}
    assert load_settings(toml, env).physics_backend == "auto"
    assert load_settings(toml, env, {"physics_backend": "numpy"}).physics_backend == "numpy"


@pytest.mark.parametrize(("where", "source"), [
    ("toml", "dve.toml: physics_backend"),
    ("env", "DVE_PHYSICS_BACKEND: physics_backend"),
    ("flag", "command line: physics_backend"),
])
def test_a_bad_value_names_its_source(tmp_path: Path, where: str, source: str) -> None:
    toml = tmp_path / "dve.toml"
    toml.write_text('physics_backend = "cuda"\n' if where == "toml" else "")
    env = {"DVE_PHYSICS_BACKEND": "cuda"} if where == "env" else {}
    flags = {"physics_backend": "cuda"} if where == "flag" else {}
    with pytest.raises(ConfigError) as caught:
        load_settings(toml, env, flags)
    assert str(caught.value).endswith(f"{source}: must be one of numpy, opencl, auto, "
                                      "got 'cuda'"), caught.value


def test_a_bad_value_exits_2_with_one_line() -> None:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DVE_")}
    done = subprocess.run([sys.executable, "-m", "dve", "server"], capture_output=True,
                          text=True, timeout=60, env={**env, "DVE_PHYSICS_BACKEND": "gpu"})
    assert done.returncode == 2, done.stderr
    assert done.stderr.strip().splitlines() == [
        "dve server: configuration error: DVE_PHYSICS_BACKEND: physics_backend: "
        "must be one of numpy, opencl, auto, got 'gpu'"]


def test_the_flag_is_in_the_help() -> None:
    done = subprocess.run([sys.executable, "-m", "dve", "server", "--help"],
                          capture_output=True, text=True, timeout=60)
    assert "--physics-backend [numpy|opencl|auto]" in done.stdout


# ---------------------------------------------------------------------- choosing
def _world():
    return load_default_world().world


def _no_devices(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(backend_module, "_opencl_devices", lambda gpu_only: [])


def test_numpy_runs_nothing() -> None:
    def timer() -> float:
        raise AssertionError("numpy needs no calibration")

    assert choose_backend("numpy", _world(), DT, timer) == BackendChoice("numpy", "numpy")


@pytest.mark.parametrize("requested", ["opencl", "auto"])
def test_no_opencl_device_falls_back_to_numpy(monkeypatch: pytest.MonkeyPatch,
                                              requested: str) -> None:
    _no_devices(monkeypatch)
    choice = choose_backend(requested, _world(), DT, itertools.count().__next__)
    assert choice.name == "numpy" and choice.requested == requested
    assert choice.fallback is not None and "no OpenCL device" in choice.fallback
    assert "\n" not in choice.fallback


def test_a_kernel_build_failure_falls_back_with_the_error_line(
        monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(name: str = "auto") -> NumpyBackend:
        if name == "numpy":
            return NumpyBackend()
        raise BackendError("OpenCL device 'cpu' (OpenCL 3.0 PoCL) cannot run the kernels: "
                           "clBuildProgram failed\nBuild log:\n<source>:3:1: warning: x\n"
                           "error: unknown type name 'double3'\n1 error generated.")

    monkeypatch.setattr("dve.sim.physics.step.select_backend", broken)
    choice = choose_backend("opencl", _world(), DT, itertools.count().__next__)
    assert choice == BackendChoice("numpy", "opencl",
                                   fallback="error: unknown type name 'double3'")


def _timed(monkeypatch: pytest.MonkeyPatch, seconds_per_step: dict[str, float]
           ) -> Callable[[], float]:
    """Steps that take a fixed time per backend on a fake clock (the step itself runs)."""
    from dve.sim.physics import step as step_module

    clock = [0.0]
    real = step_module.step

    def step(world, dt, config):
        clock[0] += seconds_per_step[config.backend]
        return real(world, dt, step_module.StepConfig(backend="numpy"))

    monkeypatch.setattr(step_module, "step", step)
    return lambda: clock[0]


@pytest.mark.parametrize(("numpy_s", "opencl_s", "chosen"), [
    (0.004, 0.001, "opencl"),
    (0.001, 0.004, "numpy"),
])
def test_auto_keeps_the_faster(monkeypatch: pytest.MonkeyPatch, numpy_s: float,
                               opencl_s: float, chosen: str) -> None:
    timer = _timed(monkeypatch, {"numpy": numpy_s, "opencl": opencl_s})
    world = _world()
    before = world.position.copy(), world.time
    choice = choose_backend("auto", world, DT, timer)
    assert choice.name == chosen and choice.fallback is None
    assert choice.step_ms == pytest.approx({"numpy": numpy_s * 1e3, "opencl": opencl_s * 1e3})
    np.testing.assert_array_equal(world.position, before[0])  # trials run on copies
    assert world.time == before[1] and world.contact_cache is None


# ---------------------------------------------------------------------- the log line
class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


@pytest.fixture
def lines() -> Iterator[_Lines]:
    logger = logging.getLogger("test_physics_backend_setting")
    logger.setLevel(logging.INFO)
    handler = _Lines()
    logger.addHandler(handler)
    yield handler
    logger.removeHandler(handler)


def test_a_forced_opencl_fallback_is_one_warning(lines: _Lines) -> None:
    log = EventLog(logging.getLogger("test_physics_backend_setting"))
    log_physics_backend(log, BackendChoice("numpy", "opencl", fallback="no OpenCL device"))
    [record] = lines.records
    assert record.levelno == logging.WARNING and record.msg == "physics_backend_fallback"
    assert record.fields == {"reason": "no OpenCL device", "chosen": "numpy"}


def test_auto_logs_what_it_measured(lines: _Lines) -> None:
    log = EventLog(logging.getLogger("test_physics_backend_setting"))
    log_physics_backend(log, BackendChoice("opencl", "auto", {"numpy": 4.0, "opencl": 1.25}))
    [record] = lines.records
    assert record.levelno == logging.INFO and record.msg == "physics_backend"
    assert record.fields == {"requested": "auto", "chosen": "opencl", "numpy_ms": 4.0,
                             "opencl_ms": 1.25}


# ---------------------------------------------------------------------- a real server
def _opencl_or_skip() -> None:
    try:
        backend_module.select_backend("opencl")
    except BackendError as exc:
        found = str(exc).splitlines()
        why = next((line for line in found if line.startswith("error:")), found[0])
        pytest.skip(f"no usable OpenCL device here: {why[:300]}")


def _poll(value: Callable[[], int | bool | None], timeout: float,
          process: subprocess.Popen, log: Path) -> int | bool:
    """``value()`` once it is not None; fails if the server exits or time runs out."""
    deadline = time.monotonic() + timeout
    while (found := value()) is None:
        assert process.poll() is None, log.read_text()
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.1)
    return found


@pytest.mark.netns
def test_a_server_on_opencl_starts_on_the_default_world_and_ticks(
        netns: NetNamespace, tmp_path: Path) -> None:
    _opencl_or_skip()
    from dve.client.status import StatusUnavailable, query_status

    log = tmp_path / "server.log"
    with log.open("ab") as handle:
        process = netns.popen([sys.executable, "-m", "dve", "server", "--metrics-port", "0",
                               "--physics-backend", "opencl"],
                              stdout=handle, stderr=subprocess.STDOUT)
    try:
        def ticks() -> int | None:
            try:
                return int(query_status(("127.0.0.1", 3001), 1.0)["ticks"])
            except (StatusUnavailable, OSError):
                return None

        first = _poll(ticks, 60.0, process, log)  # a cold start builds the kernels
        _poll(lambda: (ticks() or 0) > first + 10 or None, 10.0, process, log)
    finally:
        process.terminate()
        process.wait(10)
    text = log.read_text()
    assert "physics_backend" in text and "chosen=opencl" in text, text
    assert "physics_backend_fallback" not in text and "Traceback" not in text, text


# ---------------------------------------------------------------------- dve loadtest
def test_loadtest_refuses_a_backend_for_a_running_server() -> None:
    from click.testing import CliRunner

    from dve.cli import cli

    done = CliRunner().invoke(cli, ["loadtest", "--server", "127.0.0.1:3001",
                                    "--physics-backend", "opencl"])
    assert done.exit_code == 2 and "applies to a spawned server" in done.output, done.output


@pytest.mark.netns
def test_loadtest_spawns_its_server_on_the_backend(netns: NetNamespace, tmp_path: Path) -> None:
    from click.testing import CliRunner

    from dve.cli import cli

    out = tmp_path / "lt"
    done = CliRunner().invoke(cli, [
        "loadtest", "--clients", "2", "--entities", "100", "--duration", "2", "--ramp", "0.5",
        "--quiet", "--out", str(out), "--physics-backend", "auto"])
    assert done.exit_code == 0, done.output
    assert '"physics_backend": "auto"' in (out / "report.json").read_text()
    log = (out / "server.log").read_text()
    assert " physics_backend requested=auto chosen=" in log and " numpy_ms=" in log, log
