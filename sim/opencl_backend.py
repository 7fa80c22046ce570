"""OpenCL implementation of the solver sub-step loop, sphere contacts and integration.

All per-step arrays are uploaded once, the whole sub-step loop (gravity, targets, warm
start, colour sweeps, motion) runs as device kernels, and only the results come back.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .backend import as_f64, as_i32, kernel_source


class OpenCLBackend:
    """Runs the heavy kernels on one OpenCL device (double precision)."""

    name = "opencl"

    def __init__(self, device: Any) -> None:
        import pyopencl as cl

        self.cl = cl
        self.device = device
        self.ctx = cl.Context([device])
        self.queue = cl.CommandQueue(self.ctx)
        self.prg = cl.Program(self.ctx, kernel_source()).build()
        self.k = {name: getattr(self.prg, name) for name in (
            "add_gravity", "advance", "targets", "warm_apply", "sweep", "sphere_pairs",
            "integrate")}

    def _buf(self, host: np.ndarray, write: bool = False) -> Any:
        mf = self.cl.mem_flags
        flags = (mf.READ_WRITE if write else mf.READ_ONLY) | mf.COPY_HOST_PTR
        return self.cl.Buffer(self.ctx, flags, hostbuf=host if host.size else np.zeros(1))

    def _run(self, name: str, size: int, *args: Any) -> None:
        if size > 0:
            self.k[name](self.queue, (size,), None, *args)

    def substeps(self, batch: Any, colors: list[np.ndarray], lam: np.ndarray,
                 gravity_dv: np.ndarray, target: Any, h: float, substeps: int,
                 iterations: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Device version of ``solver._substeps``; updates ``batch.bodies`` and ``lam``."""
        bd, j = batch.bodies, batch.j
        n, m = bd.n, lam.shape[0]
        i32, f64 = np.int32, np.float64
        v, w = as_f64(bd.v), as_f64(bd.w)
        lam_h = as_f64(lam)
        gv, gw, glam = self._buf(v, True), self._buf(w, True), self._buf(lam_h, True)
        disp = np.zeros((n, 3))
        turn = np.zeros((n, 3))
        total = np.zeros(m)
        gdisp, gturn, gtotal = self._buf(disp, True), self._buf(turn, True), self._buf(total, True)
        goal = self._buf(np.zeros(m), True)
        ga, gb = self._buf(as_i32(batch.a)), self._buf(as_i32(batch.b))
        ginv = self._buf(as_f64(bd.inv_mass))
        jd, jca, jcb = self._buf(as_f64(j.d)), self._buf(as_f64(j.ca)), self._buf(as_f64(j.cb))
        jia, jib, jk = self._buf(as_f64(j.ia)), self._buf(as_f64(j.ib)), self._buf(as_f64(j.k))
        gmu = self._buf(as_f64(batch.mu))
        gra, grb = self._buf(as_f64(target.ra)), self._buf(as_f64(target.rb))
        gdepth = self._buf(as_f64(target.depth))
        ggdv = self._buf(as_f64(gravity_dv))
        gidx = [(self._buf(as_i32(idx)), i32(idx.shape[0])) for idx in colors]
        for s in range(substeps):
            self._run("add_gravity", 3 * n, gv, ggdv, i32(3 * n))
            self._run("targets", m, goal, gtotal, glam, ga, gb, gra, grb, jd, gdepth, gdisp,
                      gturn, f64(h), f64(target.baumgarte), f64(target.slop),
                      f64(target.max_push), i32(m), i32(s == 0))
            for idx, count in gidx:
                self._run("warm_apply", int(count), idx, count, ga, gb, gv, gw, ginv, glam, jd,
                          jia, jib)
            for _ in range(iterations):
                for idx, count in gidx:
                    self._run("sweep", int(count), idx, count, ga, gb, gv, gw, ginv, glam, goal,
                              gmu, jd, jca, jcb, jia, jib, jk)
            self._run("advance", 3 * n, gdisp, gturn, gv, gw, f64(h), i32(3 * n))
        # The last sub-step's impulses still have to be added to the total.
        self._run("targets", m, goal, gtotal, glam, ga, gb, gra, grb, jd, gdepth, gdisp, gturn,
                  f64(h), f64(target.baumgarte), f64(target.slop), f64(target.max_push),
                  i32(m), i32(0))
        cl = self.cl
        for host, dev in ((v, gv), (w, gw), (lam_h, glam), (disp, gdisp), (turn, gturn),
                          (total, gtotal)):
            if host.size:
                cl.enqueue_copy(self.queue, host, dev)
        self.queue.finish()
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
        bufs = [self._buf(x, True) for x in (depth, normal, point)]
        self._run("sphere_pairs", m, self._buf(as_i32(a)), self._buf(as_i32(b)),
                  self._buf(as_f64(pos)), self._buf(as_f64(radius)), *bufs, np.int32(m))
        for host, dev in zip((depth, normal, point), bufs, strict=True):
            self.cl.enqueue_copy(self.queue, host, dev)
        self.queue.finish()
        return depth, normal, point

    def integrate(self, position: np.ndarray, orientation: np.ndarray, disp: np.ndarray,
                  turn: np.ndarray, rows: np.ndarray) -> None:
        """In-place ``x += disp``, ``q <- exp(turn) q`` for ``rows``."""
        if rows.shape[0] == 0:
            return
        pos, q = as_f64(position), as_f64(orientation)
        gp, gq = self._buf(pos, True), self._buf(q, True)
        self._run("integrate", rows.shape[0], gp, gq, self._buf(as_f64(disp)),
                  self._buf(as_f64(turn)), self._buf(as_i32(rows)), np.int32(rows.shape[0]))
        self.cl.enqueue_copy(self.queue, pos, gp)
        self.cl.enqueue_copy(self.queue, q, gq)
        self.queue.finish()
        position[:], orientation[:] = pos, q
