"""Contact points as struct-of-arrays, plus the manifold reduction shared by all pairs."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Contacts:
    """One row per contact point between bodies ``a`` and ``b`` (world rows).

    ``normal`` points from ``a`` towards ``b``; ``depth`` is the penetration (negative for
    a gap, which the solver uses as a speculative contact); ``point`` lies midway between
    the two surfaces; ``feature`` names the touching features so the solver can match a
    contact with the same contact of the previous step (warm starting).
    """

    a: np.ndarray
    b: np.ndarray
    point: np.ndarray
    normal: np.ndarray
    depth: np.ndarray
    feature: np.ndarray

    def __len__(self) -> int:
        return self.a.shape[0]

    @staticmethod
    def empty() -> Contacts:
        return Contacts(np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 3)),
                        np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64))

    @staticmethod
    def concat(parts: list[Contacts]) -> Contacts:
        parts = [p for p in parts if len(p)]
        if not parts:
            return Contacts.empty()
        return Contacts(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                          ("a", "b", "point", "normal", "depth", "feature")))

    def select(self, keep: np.ndarray) -> Contacts:
        return Contacts(self.a[keep], self.b[keep], self.point[keep], self.normal[keep],
                        self.depth[keep], self.feature[keep])


def from_candidates(
    a: np.ndarray, b: np.ndarray, points: np.ndarray, normal: np.ndarray, depth: np.ndarray,
    valid: np.ndarray, feature: np.ndarray, feature_base: np.ndarray | int = 0,
) -> Contacts:
    """Flatten per-pair candidate arrays ``(m, K, ...)`` to contacts, keeping ``valid`` ones."""
    m = valid.shape[0]
    rows, cols = np.nonzero(valid)
    base = np.broadcast_to(np.asarray(feature_base, dtype=np.int64), (m,))
    return Contacts(a[rows], b[rows], points[rows, cols], normal[rows], depth[rows, cols],
                    base[rows] * 4096 + feature[rows, cols])


def reduce_manifold(points: np.ndarray, depth: np.ndarray, valid: np.ndarray,
                    normal: np.ndarray) -> np.ndarray:
    """Keep at most four points per pair that span the largest area (stable resting).

    Rows with four or fewer valid points keep them all. Otherwise: the deepest point, the
    point farthest from it, then the points that make the largest triangle on either side of
    that diagonal. Returns the new validity mask.
    """
    many = valid.sum(axis=1) > 4
    if not np.any(many):
        return valid
    p, d, v, n = points[many], depth[many], valid[many], normal[many]
    r = np.arange(p.shape[0])
    i0 = np.argmax(np.where(v, d, -np.inf), axis=1)
    dist = np.einsum("mkj,mkj->mk", p - p[r, i0][:, None], p - p[r, i0][:, None])
    i1 = np.argmax(np.where(v, dist, -np.inf), axis=1)
    e = p[r, i1] - p[r, i0]
    area = np.einsum("mkj,mj->mk", np.cross(e[:, None, :], p - p[r, i0][:, None]), n)
    i2 = np.argmax(np.where(v, area, -np.inf), axis=1)
    i3 = np.argmin(np.where(v, area, np.inf), axis=1)
    keep = np.zeros_like(v)
    for idx in (i0, i1, i2, i3):
        keep[r, idx] = True
    out = valid.copy()
    out[many] = keep & v
    return out
