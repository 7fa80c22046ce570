"""Contacts of spheres, capsules and boxes with the triangles of static meshes.

Meshes are one-sided: a shape only collides with a triangle whose front (the side the
counter-clockwise normal points to) its centre is on, which stops shapes being pulled
through thin geometry. Box-triangle uses the separating axis theorem over 13 axes and
prefers the triangle normal over edge axes, so boxes slide smoothly over the inner edges
between coplanar triangles.
"""

from __future__ import annotations

import numpy as np

from dve.sim.physics.contacts import Contacts, from_candidates, reduce_manifold
from dve.sim.physics.geometry import (
    clip_polygon,
    closest_point_triangle,
    closest_segment_segment,
    dot,
)
from dve.sim.physics.narrow_box import face_manifold, incident_face
from dve.sim.physics.narrow_round import ClosestFn, round_vs_convex


def triangle_closest(tri: np.ndarray, normal: np.ndarray) -> ClosestFn:
    """Distance function of triangles for :func:`narrow_round.round_vs_convex`."""

    def closest(x: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t, n = tri[rows], normal[rows]
        q = closest_point_triangle(x, t[:, 0], t[:, 1], t[:, 2])
        diff = x - q
        dist = np.linalg.norm(diff, axis=1)
        ok = dist > 1e-9
        out = np.where(ok[:, None], diff / np.where(ok, dist, 1.0)[:, None], n)
        behind = dot(diff, n) < 0.0  # centre behind the face: push out along the normal
        out = np.where(behind[:, None], n, out)
        return out, np.where(behind, -dist, dist)

    return closest


def round_triangle(a: np.ndarray, b: np.ndarray, p: np.ndarray, q: np.ndarray,
                   radius: np.ndarray, tri: np.ndarray, normal: np.ndarray, tri_index: np.ndarray,
                   capsule: np.ndarray, margin: np.ndarray) -> Contacts:
    """Spheres and capsules against mesh triangles (one-sided)."""
    front = np.maximum(dot(p - tri[:, 0], normal), dot(q - tri[:, 0], normal)) > -radius
    sel = np.nonzero(front)[0]
    return round_vs_convex(a[sel], b[sel], p[sel], q[sel], radius[sel], margin[sel],
                           triangle_closest(tri[sel], normal[sel]), capsule[sel], tri_index[sel])


def box_triangle(a: np.ndarray, b: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                 half: np.ndarray, tri: np.ndarray, normal: np.ndarray, tri_index: np.ndarray,
                 margin: np.ndarray) -> Contacts:
    """Boxes against mesh triangles: SAT over 13 axes, clipped face manifold or edge point."""
    front = dot(pos - tri[:, 0], normal) > 0.0
    a, b, pos, rot, half = a[front], b[front], pos[front], rot[front], half[front]
    tri, normal, tri_index, margin = tri[front], normal[front], tri_index[front], margin[front]
    m = a.shape[0]
    if m == 0:
        return Contacts.empty()
    r = np.arange(m)
    edges = np.roll(tri, -1, axis=1) - tri  # (m, 3, 3): edge k runs v_k -> v_k+1
    box_axes = rot.transpose(0, 2, 1)
    cross = np.cross(box_axes[:, :, None, :], edges[:, None, :, :]).reshape(m, 9, 3)
    axes = np.concatenate((normal[:, None], box_axes, cross), axis=1)  # (m, 13, 3)
    length = np.linalg.norm(axes, axis=2)
    ok = length > 1e-9
    axes = axes / np.where(ok, length, 1.0)[..., None]
    tri_proj = np.einsum("mkj,mvj->mkv", axes, tri)
    centre = np.einsum("mkj,mj->mk", axes, pos)
    # Orient every axis from the triangle towards the box (the normal keeps its direction).
    flip = centre < tri_proj.mean(axis=2)
    flip[:, 0] = False
    sign = np.where(flip, -1.0, 1.0)
    axes = axes * sign[..., None]
    tri_proj *= sign[..., None]
    centre *= sign
    box_r = np.abs(np.einsum("mkj,mji->mki", axes, rot)) @ half[:, :, None]
    overlap = tri_proj.max(axis=2) - (centre - box_r[..., 0])
    overlap = np.where(ok, overlap, np.inf)
    keep = overlap.min(axis=1) > -margin
    o_face = overlap[:, 0]
    k_box = np.argmin(overlap[:, 1:4], axis=1) + 1
    k_edge = np.argmin(overlap[:, 4:13], axis=1) + 4
    o_box, o_edge = overlap[r, k_box], overlap[r, k_edge]
    use_box = o_box + 5e-3 + 0.1 * np.abs(o_face) < o_face
    best = np.where(use_box, k_box, 0)
    o_best = np.where(use_box, o_box, o_face)
    use_edge = o_edge + 5e-3 + 0.1 * np.abs(o_best) < o_best
    best = np.where(use_edge, k_edge, best)
    n = -axes[r, best]  # from the box (a) towards the triangle (b)

    parts = []
    sel = np.nonzero(keep & (best == 0))[0]
    if sel.shape[0]:
        parts.append(_triangle_face(a[sel], b[sel], pos[sel], rot[sel], half[sel], tri[sel],
                                    normal[sel], tri_index[sel], margin[sel]))
    sel = np.nonzero(keep & (best >= 1) & (best <= 3))[0]
    if sel.shape[0]:
        m2 = sel.shape[0]
        poly = tri[sel]
        pts, depth, valid, code = face_manifold(
            pos[sel], rot[sel], half[sel], best[sel] - 1, n[sel], poly,
            np.ones((m2, 3), dtype=bool), np.broadcast_to(np.arange(3), (m2, 3)).copy())
        valid &= depth > -margin[sel, None]
        valid = reduce_manifold(pts, depth, valid, n[sel])
        point = pts + n[sel, None] * (0.5 * depth)[..., None]
        parts.append(from_candidates(a[sel], b[sel], point, n[sel], depth, valid, code + 512,
                                     tri_index[sel]))
    sel = np.nonzero(keep & (best >= 4))[0]
    if sel.shape[0]:
        parts.append(_edge(a[sel], b[sel], pos[sel], rot[sel], half[sel], tri[sel], n[sel],
                           best[sel], overlap[sel, best[sel]], tri_index[sel]))
    return Contacts.concat(parts)


def _triangle_face(a: np.ndarray, b: np.ndarray, pos: np.ndarray, rot: np.ndarray,
                   half: np.ndarray, tri: np.ndarray, normal: np.ndarray, tri_index: np.ndarray,
                   margin: np.ndarray) -> Contacts:
    """Triangle face as reference: the box's incident face clipped to the triangle."""
    m = a.shape[0]
    corners, inc_code = incident_face(pos, rot, half, normal)
    edges = np.roll(tri, -1, axis=1) - tri
    side_n = np.cross(edges, normal[:, None])
    side_n /= np.linalg.norm(side_n, axis=2, keepdims=True)
    side_d = dot(side_n, tri)
    pts, valid, code = clip_polygon(corners, np.ones((m, 4), dtype=bool),
                                    np.broadcast_to(np.arange(4), (m, 4)).copy(), side_n, side_d)
    depth = dot(tri[:, 0], normal)[:, None] - dot(pts, normal[:, None])
    valid &= depth > -margin[:, None]
    valid = reduce_manifold(pts, depth, valid, -normal)
    point = pts + normal[:, None] * (0.5 * depth)[..., None]
    return from_candidates(a, b, point, -normal, depth, valid, code + 64 * inc_code[:, None],
                           tri_index)


def _edge(a: np.ndarray, b: np.ndarray, pos: np.ndarray, rot: np.ndarray, half: np.ndarray,
          tri: np.ndarray, n: np.ndarray, best: np.ndarray, overlap: np.ndarray,
          tri_index: np.ndarray) -> Contacts:
    """Edge-edge case: closest points of the box edge and the triangle edge."""
    m = a.shape[0]
    r = np.arange(m)
    i, k = (best - 4) // 3, (best - 4) % 3
    s = np.sign(np.einsum("mji,mj->mi", rot, n)) * half
    s[r, i] = 0.0
    centre = pos + np.einsum("mij,mj->mi", rot, s)
    d = rot[r, :, i] * half[r, i][:, None]
    v0, v1 = tri[r, k], tri[r, (k + 1) % 3]
    sp, tp = closest_segment_segment(centre - d, centre + d, v0, v1)
    ca = centre - d + 2.0 * d * sp[:, None]
    cb = v0 + (v1 - v0) * tp[:, None]
    return Contacts(a, b, 0.5 * (ca + cb), n, overlap, tri_index * 4096 + 1024 + best)
