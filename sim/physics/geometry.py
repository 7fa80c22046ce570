"""Vectorized closest-point and clipping routines used by the narrow phase.

Every function works on a batch: leading axis = one query per row.
"""

from __future__ import annotations

import numpy as np


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product over the last axis."""
    return np.einsum("...i,...i->...", a, b)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis, broadcasting: three to seven times faster than
    ``np.cross`` on the per-tick arrays (which goes through ``moveaxis`` on every call)."""
    a = np.asarray(a)
    b = np.asarray(b)
    if a.shape == b.shape and a.dtype == b.dtype:  # the usual case, without the 5 us of
        out = np.empty(a.shape, a.dtype)            # broadcast_shapes and result_type
    else:
        out = np.empty(np.broadcast_shapes(a.shape, b.shape), np.result_type(a, b))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    np.subtract(a1 * b2, a2 * b1, out=out[..., 0])
    np.subtract(a2 * b0, a0 * b2, out=out[..., 1])
    np.subtract(a0 * b1, a1 * b0, out=out[..., 2])
    return out


def norm(a: np.ndarray) -> np.ndarray:
    """Row-wise length over the last axis (3x faster than ``np.linalg.norm(a, axis=-1)``,
    which the per-tick paths call on every body)."""
    return np.sqrt(np.einsum("...i,...i->...", a, a))


def safe_normalize(v: np.ndarray, fallback: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors and lengths; rows shorter than 1e-12 get ``fallback``."""
    length = np.linalg.norm(v, axis=-1)
    ok = length > 1e-12
    unit = np.where(ok[..., None], v / np.where(ok, length, 1.0)[..., None], fallback)
    return unit, length


def closest_segment_segment(
    p1: np.ndarray, q1: np.ndarray, p2: np.ndarray, q2: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Parameters ``(s, t)`` in [0, 1] of the closest points of segments p1q1 and p2q2.

    Ericson, Real-Time Collision Detection, 5.1.9; degenerate segments (points) allowed.
    """
    d1, d2, r = q1 - p1, q2 - p2, p1 - p2
    a, e, f = dot(d1, d1), dot(d2, d2), dot(d2, r)
    c, b = dot(d1, r), dot(d1, d2)
    eps = 1e-12
    denom = a * e - b * b
    s = np.where(denom > eps, np.clip((b * f - c * e) / np.where(denom > eps, denom, 1.0), 0, 1),
                 0.0)
    s = np.where(a <= eps, 0.0, s)
    t = np.where(e > eps, (b * s + f) / np.where(e > eps, e, 1.0), 0.0)
    # Re-clamp t and recompute s where t left [0, 1].
    t_c = np.clip(t, 0.0, 1.0)
    s = np.where((t != t_c) & (a > eps), np.clip((t_c * b - c) / np.where(a > eps, a, 1.0),
                                                 0.0, 1.0), s)
    return s, t_c


def closest_point_triangle(p: np.ndarray, a: np.ndarray, b: np.ndarray,
                           c: np.ndarray) -> np.ndarray:
    """Closest point to ``p`` on triangles ``abc`` (Ericson 5.1.5, all Voronoi regions)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = dot(ab, ap), dot(ac, ap)
    bp = p - b
    d3, d4 = dot(ab, bp), dot(ac, bp)
    cp = p - c
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    denom = np.where(np.abs(denom) > 1e-30, denom, 1e-30)
    v = vb / denom
    w = vc / denom
    out = a + ab * v[:, None] + ac * w[:, None]  # interior
    # Edges (checked before vertices so vertex regions win where both apply).
    def _ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
        return num / np.where(np.abs(den) > 1e-30, den, 1e-30)

    bc_t = _ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    on_bc = (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0)
    out = np.where(on_bc[:, None], b + (c - b) * bc_t[:, None], out)
    ac_t = _ratio(d2, d2 - d6)
    on_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
    out = np.where(on_ac[:, None], a + ac * ac_t[:, None], out)
    ab_t = _ratio(d1, d1 - d3)
    on_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
    out = np.where(on_ab[:, None], a + ab * ab_t[:, None], out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[:, None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[:, None], b, out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[:, None], a, out)
    return out


def box_signed_distance(p_local: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Signed distance from box-frame points to boxes centred at the origin."""
    q = np.abs(p_local) - half
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
    inside = np.minimum(q.max(axis=-1), 0.0)
    return outside + inside


def clip_polygon(poly: np.ndarray, valid: np.ndarray, code: np.ndarray,
                 plane_n: np.ndarray, plane_d: np.ndarray,
                 max_vertices: int = 8) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sutherland-Hodgman clipping of convex polygons against half-spaces ``n.x <= d``.

    ``poly`` is ``(m, K, 3)`` with the valid vertices first (in cyclic order); ``code`` tags
    each vertex with a feature number, new vertices get a code derived from their edge and
    plane. Loops over the planes only, never over polygons.
    """
    for p in range(plane_n.shape[1]):
        k = poly.shape[1]
        count = valid.sum(axis=1)
        idx = np.arange(k)[None, :]
        nxt = np.where(idx + 1 < count[:, None], idx + 1, 0)
        dist = dot(poly, plane_n[:, p][:, None, :]) - plane_d[:, p][:, None]
        inside = valid & (dist <= 0.0)
        p_next = np.take_along_axis(poly, nxt[..., None], axis=1)
        d_next = np.take_along_axis(dist, nxt, axis=1)
        in_next = np.take_along_axis(inside, nxt, axis=1)
        c_next = np.take_along_axis(code, nxt, axis=1)
        crosses = valid & (inside != in_next)
        t = dist / np.where(crosses, dist - d_next, 1.0)
        inter = poly + (p_next - poly) * t[..., None]
        cand = np.stack((poly, inter), axis=2).reshape(poly.shape[0], 2 * k, 3)
        mask = np.stack((inside, crosses), axis=2).reshape(poly.shape[0], 2 * k)
        inter_code = (code * 131 + c_next * 17 + 7 * (p + 1)) % 4093
        ccode = np.stack((code, inter_code), axis=2).reshape(poly.shape[0], 2 * k)
        order = np.argsort(~mask, axis=1, kind="stable")[:, :max_vertices]
        poly = np.take_along_axis(cand, order[..., None], axis=1)
        valid = np.take_along_axis(mask, order, axis=1)
        code = np.take_along_axis(ccode, order, axis=1)
    return poly, valid, code
