"""Compute backends: numpy (the reference) and OpenCL (heavy kernels on a device).

``select_backend("auto")`` picks OpenCL only when an OpenCL *GPU* with double precision
is present (a CPU device such as PoCL runs the kernels correctly but not faster than
numpy) and falls back to numpy when there is none or it cannot be set up; ``"numpy"`` and
``"opencl"`` force a choice, and a forced ``"opencl"`` that cannot run raises
:class:`BackendError`. The OpenCL backend offers device twins of the contact solver's
sub-step loop, the broad-phase grid pairs (``self_pairs``), sphere-sphere, sphere-box,
box-plane and box-box contacts and the position integration; a step runs each one that
``collision``, ``solver`` and ``integrate`` hand to the backend. Results agree with numpy
to round-off (tolerances in tests/test_sim_backend.py), not bit for bit; broad-phase pairs
are identical.

A server does not take ``select_backend("auto")``'s guess: :func:`choose_backend` times a
few steps of a copy of its world on each backend at start-up and keeps the faster, and a
wanted OpenCL device that cannot build or run the kernels leaves it on numpy with the
device's reason instead of failing the start.
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from importlib import resources
from typing import TYPE_CHECKING, Any

import numpy as np

from dve.sim.errors import BackendError

if TYPE_CHECKING:
    from dve.sim.physics.step import StepConfig
    from dve.sim.physics.world import World

#: Steps :func:`choose_backend` times per backend, after one untimed step that builds the
#: kernels and warms the caches: enough to rank them, short enough for a start-up.
CALIBRATION_STEPS = 5


class NumpyBackend:
    """Marker for the reference implementation (everything runs in the numpy modules)."""

    name = "numpy"


def _opencl_devices(gpu_only: bool) -> list[Any]:
    try:
        import pyopencl as cl
    except ImportError:
        return []
    found = []
    try:
        for platform in cl.get_platforms():
            for device in platform.get_devices():
                if gpu_only and not device.type & cl.device_type.GPU:
                    continue
                if device.double_fp_config:
                    found.append(device)
    except cl.Error:  # no ICD loader / no platform (PLATFORM_NOT_FOUND_KHR)
        return []
    return found


def select_backend(name: str = "auto") -> NumpyBackend | Any:
    """Resolve a backend name to a backend object."""
    if name == "numpy":
        return NumpyBackend()
    if name not in ("auto", "opencl"):
        raise BackendError(f"unknown backend {name!r} (auto, numpy, opencl)")
    devices = _opencl_devices(gpu_only=name == "auto")
    if not devices:
        if name == "auto":
            return NumpyBackend()
        raise BackendError("no OpenCL device with double precision found "
                           "(is pyopencl installed with an ICD such as PoCL?)")
    import pyopencl as cl

    from dve.sim.opencl.backend import OpenCLBackend

    # The first device whose kernels build: two ICDs may drive the same CPU (the PyPI PoCL
    # and the distribution's), and an older LLVM cannot compile for a newer CPU at all.
    failures = []
    for device in devices:
        try:
            return OpenCLBackend(device)
        except cl.Error as exc:  # context or kernel build failed on this device
            failures.append(f"OpenCL device {device.name!r} "
                            f"({device.platform.version}) cannot run the kernels: {exc}")
    if name == "auto":
        return NumpyBackend()
    raise BackendError("\n".join(failures))


def kernel_source(name: str) -> str:
    """The OpenCL C source ``name`` shipped in ``sim/data``."""
    return (resources.files("dve.sim") / "data" / name).read_text()


def as_f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


@dataclass(frozen=True)
class BackendChoice:
    """The backend to run (``name``: "numpy" or "opencl") for the ``requested`` setting, the
    mean step time in ms of each backend that was timed, and, when OpenCL was wanted but
    cannot run here, the device's reason on one line (``fallback``)."""

    name: str
    requested: str
    step_ms: Mapping[str, float] = field(default_factory=dict)
    fallback: str | None = None


def choose_backend(requested: str, world: World, dt: float, timer: Callable[[], float],
                   steps: int = CALIBRATION_STEPS, config: StepConfig | None = None
                   ) -> BackendChoice:
    """Resolve a ``physics_backend`` setting for ``world`` stepped with ``config`` (default
    ``StepConfig()``) on this host; ``world`` is never stepped (the trials run on copies)
    and ``timer`` is the clock (seconds).

    "numpy" is taken as is, with nothing run. "opencl" runs ``steps`` steps on the device,
    so a device that cannot build or run the kernels is found now, not in the first tick.
    "auto" also times numpy and keeps the faster for this world's size on this device."""
    if requested == "numpy":
        return BackendChoice("numpy", requested)
    if requested not in ("opencl", "auto"):
        raise BackendError(f"unknown backend {requested!r} (auto, numpy, opencl)")
    try:
        opencl_ms = _step_ms(world, dt, "opencl", timer, steps, config)
    except _opencl_failures() as exc:
        return BackendChoice("numpy", requested, fallback=_one_line(exc))
    if requested == "opencl":
        return BackendChoice("opencl", requested, {"opencl": opencl_ms})
    numpy_ms = _step_ms(world, dt, "numpy", timer, steps, config)
    return BackendChoice("opencl" if opencl_ms < numpy_ms else "numpy", requested,
                         {"numpy": numpy_ms, "opencl": opencl_ms})


def _step_ms(world: World, dt: float, backend: str, timer: Callable[[], float],
             steps: int, config: StepConfig | None) -> float:
    """Mean ms per step of a copy of ``world`` (its step cache, which may hold a device
    context, is left behind) on ``backend``, after one untimed warm-up step."""
    from dve.sim.physics.step import StepConfig, step  # step imports this module

    trial = copy.deepcopy(world, {id(world.contact_cache): None})
    on_backend = replace(config or StepConfig(), backend=backend)
    step(trial, dt, on_backend)
    start = timer()
    for _ in range(steps):
        step(trial, dt, on_backend)
    return (timer() - start) * 1e3 / steps


def _opencl_failures() -> tuple[type[Exception], ...]:
    """What an OpenCL device that cannot run the kernels raises (pyopencl is optional)."""
    try:
        import pyopencl as cl
    except ImportError:
        return (BackendError,)
    return (BackendError, cl.Error)


def _one_line(exc: Exception) -> str:
    """A device error for one log line: a build log's first ``error:`` line, else its first."""
    lines = str(exc).strip().splitlines() or [type(exc).__name__]
    why = next((line for line in lines if line.lstrip().startswith("error:")), lines[0])
    return why.strip()[:300]
