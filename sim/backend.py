"""Compute backends: numpy (the reference) and OpenCL (heavy kernels on a device).

``select_backend("auto")`` picks OpenCL only when an OpenCL *GPU* is present (a CPU device
such as PoCL runs the kernels correctly but not faster than numpy); ``"numpy"`` and
``"opencl"`` force a choice. The OpenCL backend runs the contact solver's whole sub-step
loop on the device, sphere-sphere contacts and the position integration; the other stages
stay on numpy. Results agree with numpy to round-off (see tests), not bit for bit.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

import numpy as np

from .errors import BackendError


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
    except cl.Error:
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
        raise BackendError("no OpenCL device with double precision found")
    from .opencl_backend import OpenCLBackend

    return OpenCLBackend(devices[0])


def kernel_source() -> str:
    """The OpenCL C source shipped in ``sim/data``."""
    return (resources.files("dve.sim") / "data" / "solver_kernels.cl").read_text()


def as_f64(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def as_i32(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.int32)
