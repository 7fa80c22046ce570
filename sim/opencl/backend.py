"""OpenCL implementation of the heavy kernels: the solver sub-step loop, the broad phase,
sphere-sphere, sphere-box, box-plane and box-box contacts, and the position integration.

The solver uploads all per-step arrays once, runs the whole sub-step loop (gravity,
targets, warm start, colour sweeps, motion) as device kernels and reads only the results
back. The broad phase and box contacts live in :mod:`opencl_broadphase` and
:mod:`opencl_boxes`; this class owns the device context and the buffer helpers they share.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dve.sim.opencl import boxes as opencl_boxes
from dve.sim.opencl import broadphase as opencl_broadphase
from dve.sim.physics.backend import as_f64, kernel_source
from dve.sim.physics.broadphase import StaticGrid
from dve.sim.physics.contacts import Contacts

_PROGRAMS = ("solver_kernels.cl", "broadphase_kernels.cl", "box_kernels.cl")
_MAX_GROUP = 256


class OpenCLBackend:
    """Runs the heavy kernels on one OpenCL device (double precision)."""

    name = "opencl"

    def __init__(self, device: Any) -> None:
        import pyopencl as cl

        self.cl = cl
        self.device = device
        self.ctx = cl.Context([device])
        self.queue = cl.CommandQueue(self.ctx)
        self.k: dict[str, Any] = {}
        for source in _PROGRAMS:
            program = cl.Program(self.ctx, kernel_source(source)).build()
            self.k.update({kernel.function_name: kernel for kernel in program.all_kernels()})
        limit = min(kernel.get_work_group_info(cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                               device) for kernel in self.k.values())
        self.group_size = 1 << (min(limit, _MAX_GROUP).bit_length() - 1)
        self._static: opencl_broadphase.StaticUpload | None = None

    # -- buffer helpers shared by the kernel modules ------------------------------------

    def buffer(self, host: np.ndarray, dtype: Any = np.float64, write: bool = False) -> Any:
        """A device copy of ``host`` converted to ``dtype`` (empty arrays get one element)."""
        data = np.ascontiguousarray(host, dtype=dtype)
        mf = self.cl.mem_flags
        flags = (mf.READ_WRITE if write else mf.READ_ONLY) | mf.COPY_HOST_PTR
        return self.cl.Buffer(self.ctx, flags, hostbuf=data if data.size else np.zeros(1, dtype))

    def scratch(self, count: int, dtype: Any = np.float64) -> Any:
        """An uninitialised device array of ``count`` elements."""
        size = max(int(count), 1) * np.dtype(dtype).itemsize
        return self.cl.Buffer(self.ctx, self.cl.mem_flags.READ_WRITE, size)

    def launch(self, name: str, size: int, *args: Any) -> None:
        """Enqueue kernel ``name`` over ``size`` work items in groups of ``group_size``.

        The global size is rounded up (kernels check their bounds) and the group size is
        fixed, so a device compiler that specialises kernels per group size (PoCL) builds
        each kernel once instead of once per problem size.
        """
        if size <= 0:
            return
        group = self.group_size
        self.k[name](self.queue, (-(-size // group) * group,), (group,), *args)

    def read(self, host: np.ndarray, buf: Any, offset: int = 0) -> None:
        """Blocking copy of ``buf`` (from element ``offset``) into ``host``."""
        if host.size:
            self.cl.enqueue_copy(self.queue, host, buf, src_offset=offset * host.itemsize)

    def copy(self, dst: Any, src: Any, nbytes: int) -> None:
        self.cl.enqueue_copy(self.queue, dst, src, byte_count=nbytes)

    # -- kernels ------------------------------------------------------------------------

    def self_pairs(self, lo: np.ndarray, hi: np.ndarray,
                   cell: float) -> tuple[np.ndarray, np.ndarray]:
        """``broadphase.self_pairs`` on the device: the same pairs in the same order."""
        return opencl_broadphase.self_pairs(self, lo, hi, cell)

    def static_pairs(self, grid: StaticGrid, lo: np.ndarray,
                     hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``grid.query(lo, hi)`` on the device; the grid is uploaded once while it lives."""
        if self._static is None or self._static.grid is not grid:
            self._static = opencl_broadphase.StaticUpload(self, grid)
        return opencl_broadphase.static_pairs(self, self._static, lo, hi)

    def sphere_box(self, a: np.ndarray, b: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                   dims: np.ndarray, margin: np.ndarray) -> Contacts:
        """Sphere rows ``a`` against box rows ``b`` within ``margin`` (per pair)."""
        return opencl_boxes.sphere_box(self, a, b, pos, rot, dims, margin)

    def box_plane(self, a: np.ndarray, b: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                  dims: np.ndarray, margin: np.ndarray) -> Contacts:
        """Box rows ``a`` against plane rows ``b``: up to four corners per pair."""
        return opencl_boxes.box_plane(self, a, b, pos, rot, dims, margin)

    def box_box(self, a: np.ndarray, b: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                dims: np.ndarray, margin: np.ndarray) -> Contacts:
        """Box pairs by SAT with a manifold of up to four points (``narrow_box.box_box``)."""
        return opencl_boxes.box_box(self, a, b, pos, rot, dims, margin)

    def substeps(self, batch: Any, colors: list[np.ndarray], lam: np.ndarray,
                 gravity_dv: np.ndarray, target: Any, h: float, substeps: int,
                 iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Device version of ``solver._substeps``; updates ``batch.bodies`` and ``lam``."""
        bd, j = batch.bodies, batch.j
        n, m = bd.n, lam.shape[0]
        i32, f64 = np.int32, np.float64
        v, w = as_f64(bd.v), as_f64(bd.w)
        lam_h = as_f64(lam)
        disp, turn, total = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(m)
        outputs = (v, w, lam_h, disp, turn, total)
        gv, gw, glam, gdisp, gturn, gtotal = (self.buffer(x, write=True) for x in outputs)
        goal = self.scratch(m)
        ga, gb = self.buffer(batch.a, np.int32), self.buffer(batch.b, np.int32)
        ginv = self.buffer(bd.inv_mass)
        jd, jca, jcb = self.buffer(j.d), self.buffer(j.ca), self.buffer(j.cb)
        jia, jib, jk = self.buffer(j.ia), self.buffer(j.ib), self.buffer(j.k)
        gmu = self.buffer(batch.mu)
        gra, grb = self.buffer(target.ra), self.buffer(target.rb)
        gdepth = self.buffer(target.depth)
        ggdv = self.buffer(gravity_dv)
        gidx = [(self.buffer(idx, np.int32), i32(idx.shape[0])) for idx in colors]
        for s in range(substeps):
            self.launch("add_gravity", 3 * n, gv, ggdv, i32(3 * n))
            self.launch("targets", m, goal, gtotal, glam, ga, gb, gra, grb, jd, gdepth, gdisp,
                        gturn, f64(h), f64(target.baumgarte), f64(target.slop),
                        f64(target.max_push), i32(m), i32(s == 0))
            for idx, count in gidx:
                self.launch("warm_apply", int(count), idx, count, ga, gb, gv, gw, ginv, glam, jd,
                            jia, jib)
            for it in range(iterations):  # alternate the colour order, as the numpy loop
                for idx, count in (gidx if it % 2 == 0 else gidx[::-1]):
                    self.launch("sweep", int(count), idx, count, ga, gb, gv, gw, ginv, glam, goal,
                                gmu, jd, jca, jcb, jia, jib, jk)
            self.launch("advance", 3 * n, gdisp, gturn, gv, gw, f64(h), i32(3 * n))
        # The last sub-step's impulses still have to be added to the total.
        self.launch("targets", m, goal, gtotal, glam, ga, gb, gra, grb, jd, gdepth, gdisp, gturn,
                    f64(h), f64(target.baumgarte), f64(target.slop), f64(target.max_push),
                    i32(m), i32(0))
        for host, buf in zip(outputs, (gv, gw, glam, gdisp, gturn, gtotal), strict=True):
            self.read(host, buf)
        bd.v[:], bd.w[:] = v, w
        lam[:] = lam_h
        return total, disp, turn

    def sphere_pairs(self, a: np.ndarray, b: np.ndarray, pos: np.ndarray,
                     radius: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Depth, normal and midpoint of sphere pairs ``(a, b)`` (rows)."""
        m = a.shape[0]
        depth, normal, point = np.zeros(m), np.zeros((m, 3)), np.zeros((m, 3))
        if m == 0:
            return depth, normal, point
        bufs = [self.buffer(x, write=True) for x in (depth, normal, point)]
        self.launch("sphere_pairs", m, self.buffer(a, np.int32), self.buffer(b, np.int32),
                    self.buffer(pos), self.buffer(radius), *bufs, np.int32(m))
        for host, buf in zip((depth, normal, point), bufs, strict=True):
            self.read(host, buf)
        return depth, normal, point

    def integrate(self, position: np.ndarray, orientation: np.ndarray, disp: np.ndarray,
                  turn: np.ndarray, rows: np.ndarray) -> None:
        """In-place ``x += disp``, ``q <- exp(turn) q`` for ``rows``."""
        if rows.shape[0] == 0:
            return
        pos, q = as_f64(position), as_f64(orientation)
        gp, gq = self.buffer(pos, write=True), self.buffer(q, write=True)
        self.launch("integrate", rows.shape[0], gp, gq, self.buffer(disp),
                    self.buffer(turn), self.buffer(rows, np.int32), np.int32(rows.shape[0]))
        self.read(pos, gp)
        self.read(q, gq)
        position[:], orientation[:] = pos, q
