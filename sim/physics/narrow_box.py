"""Box contacts: box-box by the separating axis theorem, box-plane, and the box distance
function used for sphere/capsule-box.

Box-box follows the seed (ch. 6.2.6): the 15 candidate axes are the 3 + 3 face normals
and the 9 edge cross products; the axis of least overlap gives the normal. For a face axis
the manifold is the incident face clipped against the side planes of the reference face
(Sutherland-Hodgman), reduced to four points; for an edge axis it is the closest points of
the two edges.
"""

from __future__ import annotations

import numpy as np

from dve.sim.physics.contacts import Contacts, from_candidates, reduce_manifold
from dve.sim.physics.geometry import clip_polygon, closest_segment_segment, dot
from dve.sim.physics.narrow_round import ClosestFn

_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)],
                    dtype=float)
# Cyclic order of a face's corners in its two tangent directions.
_QUAD = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], dtype=float)


def box_closest(pos: np.ndarray, rot: np.ndarray, half: np.ndarray) -> ClosestFn:
    """Distance function of boxes for :func:`narrow_round.round_vs_convex`."""

    def closest(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r, h = rot[rows], half[rows]
        local = np.einsum("kji,kj->ki", r, x - pos[rows])
        q = np.clip(local, -h, h)
        diff = local - q
        out_dist = np.linalg.norm(diff, axis=1)
        outside = out_dist > 1e-12
        gap = h - np.abs(local)
        ax = np.argmin(gap, axis=1)
        k = np.arange(x.shape[0])
        n_in = np.zeros_like(local)
        n_in[k, ax] = np.where(local[k, ax] >= 0.0, 1.0, -1.0)
        n_local = np.where(outside[:, None], diff / np.where(outside, out_dist, 1.0)[:, None],
                           n_in)
        dist = np.where(outside, out_dist, -gap[k, ax])
        return np.einsum("kij,kj->ki", r, n_local), dist

    return closest


def box_plane(a: np.ndarray, b: np.ndarray, pos: np.ndarray, rot: np.ndarray, half: np.ndarray,
              plane_point: np.ndarray, plane_n: np.ndarray, margin: np.ndarray) -> Contacts:
    """Boxes against planes: the corners below the plane (at most four kept)."""
    corners = pos[:, None] + (_CORNERS[None] * half[:, None]) @ rot.transpose(0, 2, 1)
    depth = -dot(corners - plane_point[:, None], plane_n[:, None])
    valid = depth > -margin[:, None]
    valid = reduce_manifold(corners, depth, valid, -plane_n)
    point = corners + plane_n[:, None] * (0.5 * depth)[..., None]
    feature = np.broadcast_to(np.arange(8), valid.shape)
    return from_candidates(a, b, point, -plane_n, depth, valid, feature)


def _column(rot: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Per-row column ``idx`` of rotation matrices."""
    return np.take_along_axis(rot, idx[:, None, None].repeat(3, axis=1), axis=2)[:, :, 0]


def sat_axes(ra: np.ndarray, rb: np.ndarray, ha: np.ndarray, hb: np.ndarray,
             t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Overlap of two box sets on the 15 SAT axes: ``(axes (m,15,3), overlap, dist)``.

    Degenerate cross products (parallel edges) get overlap +inf so they are never chosen.
    """
    cross = np.cross(ra.transpose(0, 2, 1)[:, :, None, :],
                     rb.transpose(0, 2, 1)[:, None, :, :]).reshape(-1, 9, 3)
    axes = np.concatenate((ra.transpose(0, 2, 1), rb.transpose(0, 2, 1), cross), axis=1)
    length = np.linalg.norm(axes, axis=2)
    ok = length > 1e-6
    axes = axes / np.where(ok, length, 1.0)[..., None]
    # Batched matmul: far faster than the equivalent einsum for stacks of 3x3 products.
    proj_a = np.abs(axes @ ra) @ ha[:, :, None]
    proj_b = np.abs(axes @ rb) @ hb[:, :, None]
    dist = np.einsum("mkj,mj->mk", axes, t)
    overlap = proj_a[..., 0] + proj_b[..., 0] - np.abs(dist)
    return axes, np.where(ok, overlap, np.inf), dist


def box_box(a: np.ndarray, b: np.ndarray, pa: np.ndarray, ra: np.ndarray, ha: np.ndarray,
            pb: np.ndarray, rb: np.ndarray, hb: np.ndarray, margin: np.ndarray) -> Contacts:
    """Oriented box pairs: SAT over all 15 axes, clipped face manifold or edge contact."""
    m = a.shape[0]
    axes, overlap, dist = sat_axes(ra, rb, ha, hb, pb - pa)
    best_fa = np.argmin(overlap[:, 0:3], axis=1)
    best_fb = np.argmin(overlap[:, 3:6], axis=1) + 3
    best_e = np.argmin(overlap[:, 6:15], axis=1) + 6
    r = np.arange(m)
    o_fa, o_fb, o_e = overlap[r, best_fa], overlap[r, best_fb], overlap[r, best_e]
    use_b = o_fb + 5e-4 + 0.02 * np.abs(o_fa) < o_fa
    best_face = np.where(use_b, best_fb, best_fa)
    o_face = np.where(use_b, o_fb, o_fa)
    use_edge = o_e + 1e-3 + 0.05 * np.abs(o_face) < o_face
    best = np.where(use_edge, best_e, best_face)
    best_overlap = overlap[r, best]
    keep = overlap.min(axis=1) > -margin
    n = axes[r, best] * np.where(dist[r, best] >= 0.0, 1.0, -1.0)[:, None]

    parts = []
    face = keep & ~use_edge
    if np.any(face):
        parts.append(_face_contacts(a[face], b[face], pa[face], ra[face], ha[face], pb[face],
                                    rb[face], hb[face], n[face], best[face], margin[face]))
    edge = keep & use_edge
    if np.any(edge):
        parts.append(_edge_contacts(a[edge], b[edge], pa[edge], ra[edge], ha[edge], pb[edge],
                                    rb[edge], hb[edge], n[edge], best[edge],
                                    best_overlap[edge]))
    return Contacts.concat(parts)


def incident_face(pos: np.ndarray, rot: np.ndarray, half: np.ndarray, toward: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Corners (m, 4, 3) and face code of the box face most anti-parallel to ``toward``."""
    m = pos.shape[0]
    r = np.arange(m)
    align = np.einsum("mji,mj->mi", rot, toward)
    j = np.argmax(np.abs(align), axis=1)
    sign = -np.sign(align[r, j])
    sign = np.where(sign == 0.0, 1.0, sign)
    normal = _column(rot, j) * sign[:, None]
    center = pos + normal * half[r, j][:, None]
    j1, j2 = (j + 1) % 3, (j + 2) % 3
    s1 = _column(rot, j1) * half[r, j1][:, None]
    s2 = _column(rot, j2) * half[r, j2][:, None]
    corners = (center[:, None] + _QUAD[None, :, 0:1] * s1[:, None]
               + _QUAD[None, :, 1:2] * s2[:, None])
    code = j * 2 + (sign > 0)
    return corners, code


def face_manifold(ref_pos: np.ndarray, ref_rot: np.ndarray, ref_half: np.ndarray,
                  ref_axis: np.ndarray, ref_n: np.ndarray, poly: np.ndarray,
                  poly_valid: np.ndarray, poly_code: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Clip polygons against a box's reference face; returns (points, depth, valid, code).

    ``ref_n`` is the reference face normal (pointing out of the reference box towards the
    other shape); depth is how far each clipped point lies behind the reference face.
    """
    m = ref_pos.shape[0]
    r = np.arange(m)
    i1, i2 = (ref_axis + 1) % 3, (ref_axis + 2) % 3
    u, v = _column(ref_rot, i1), _column(ref_rot, i2)
    hu, hv = ref_half[r, i1], ref_half[r, i2]
    planes_n = np.stack((u, -u, v, -v), axis=1)
    cu, cv = dot(u, ref_pos), dot(v, ref_pos)
    # A little slack keeps corners of coincident faces as corners (stable warm starting).
    slack = 1e-3 * np.maximum(hu, hv)
    planes_d = np.stack((cu + hu, -cu + hu, cv + hv, -cv + hv), axis=1) + slack[:, None]
    pts, valid, code = clip_polygon(poly, poly_valid, poly_code, planes_n, planes_d)
    face_offset = dot(ref_n, ref_pos) + ref_half[r, ref_axis]
    depth = face_offset[:, None] - dot(pts, ref_n[:, None])
    return pts, depth, valid, code


def _face_contacts(a: np.ndarray, b: np.ndarray, pa: np.ndarray, ra: np.ndarray, ha: np.ndarray,
                   pb: np.ndarray, rb: np.ndarray, hb: np.ndarray, n: np.ndarray,
                   best: np.ndarray, margin: np.ndarray) -> Contacts:
    ref_is_a = best < 3
    sel = ref_is_a[:, None]
    ref_pos, inc_pos = np.where(sel, pa, pb), np.where(sel, pb, pa)
    ref_rot = np.where(sel[..., None], ra, rb)
    inc_rot = np.where(sel[..., None], rb, ra)
    ref_half, inc_half = np.where(sel, ha, hb), np.where(sel, hb, ha)
    ref_n = np.where(sel, n, -n)
    ref_axis = best % 3
    corners, inc_code = incident_face(inc_pos, inc_rot, inc_half, ref_n)
    m = a.shape[0]
    valid4 = np.ones((m, 4), dtype=bool)
    code4 = np.broadcast_to(np.arange(4), (m, 4)).copy()
    pts, depth, valid, code = face_manifold(ref_pos, ref_rot, ref_half, ref_axis, ref_n,
                                            corners, valid4, code4)
    valid &= depth > -margin[:, None]
    valid = reduce_manifold(pts, depth, valid, n)
    point = pts + ref_n[:, None] * (0.5 * depth)[..., None]
    base = (best * 6 + inc_code) + 64
    return from_candidates(a, b, point, n, depth, valid, code, base)


def _edge_contacts(a: np.ndarray, b: np.ndarray, pa: np.ndarray, ra: np.ndarray, ha: np.ndarray,
                   pb: np.ndarray, rb: np.ndarray, hb: np.ndarray, n: np.ndarray,
                   best: np.ndarray, overlap: np.ndarray) -> Contacts:
    m = a.shape[0]
    r = np.arange(m)
    i, j = (best - 6) // 3, (best - 6) % 3
    sa = np.sign(np.einsum("mji,mj->mi", ra, n)) * ha
    sa[r, i] = 0.0
    sb = -np.sign(np.einsum("mji,mj->mi", rb, n)) * hb
    sb[r, j] = 0.0
    ea = pa + np.einsum("mij,mj->mi", ra, sa)
    eb = pb + np.einsum("mij,mj->mi", rb, sb)
    da = _column(ra, i) * ha[r, i][:, None]
    db = _column(rb, j) * hb[r, j][:, None]
    s, t = closest_segment_segment(ea - da, ea + da, eb - db, eb + db)
    ca = ea - da + 2.0 * da * s[:, None]
    cb = eb - db + 2.0 * db * t[:, None]
    point = 0.5 * (ca + cb)
    return Contacts(a, b, point, n, overlap, np.full(m, best, dtype=np.int64))
