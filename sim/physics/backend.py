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
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np

from dve.sim.errors import BackendError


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
