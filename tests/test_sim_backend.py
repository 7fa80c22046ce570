"""Backend selection and the OpenCL kernels against the numpy reference (PoCL in CI)."""

from __future__ import annotations

import numpy as np
import pytest

from dve.sim import BodyKind, StepConfig, World, shapes, step
from dve.sim.backend import NumpyBackend, _opencl_devices, select_backend
from dve.sim.errors import BackendError
from dve.sim.shapes import ShapeType
from dve.sim.sleep import SleepConfig
from dve.sim.solver import SolverConfig

needs_opencl = pytest.mark.skipif(not _opencl_devices(gpu_only=False),
                                  reason="no OpenCL device with fp64")


def test_backend_selection() -> None:
    assert isinstance(select_backend("numpy"), NumpyBackend)
    if not _opencl_devices(gpu_only=True):
        assert isinstance(select_backend("auto"), NumpyBackend)  # CPU OpenCL is not chosen
    with pytest.raises(BackendError):
        select_backend("cuda")


def _pile() -> World:
    rng = np.random.default_rng(4)
    w = World()
    w.add_body(shapes.plane(), kind=BodyKind.STATIC)
    n = 40
    pos = np.c_[rng.uniform(-1, 1, (n, 2)), rng.uniform(0.3, 3, n)]
    w.add_bodies(np.full(n, ShapeType.SPHERE), np.tile([0.25, 0, 0], (n, 1)), pos,
                 restitution=0.3)
    w.add_body(shapes.box((0.3, 0.3, 0.3)), (0.1, 0, 3.5), angular_velocity=(1, 2, 0))
    return w


@needs_opencl
def test_opencl_matches_numpy_within_round_off() -> None:
    states = {}
    for name in ("numpy", "opencl"):
        w = _pile()
        cfg = StepConfig(backend=name, sleep=SleepConfig(enabled=False),
                         solver=SolverConfig(substeps=2, iterations=2))
        for _ in range(12):
            step(w, 1 / 60, cfg)
        states[name] = (w.position.copy(), w.orientation.copy(), w.linear_velocity.copy())
    for ref, got in zip(states["numpy"], states["opencl"], strict=True):
        assert np.allclose(ref, got, rtol=0, atol=1e-9)
