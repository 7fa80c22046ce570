"""Conservative cell-to-cell potentially visible sets by portal-sequence traversal (Teller).

From every room a depth-first search follows chains of portals. A chain is extended only while
some line could still stab all its portals: projected onto the ground plane, a directed line
crossing portals P1..Pk (each a segment, crossed in the travel direction) has every portal's
left end on its left and every right end on its right. So if no oriented line separates the
left ends from the right ends, no sightline exists and the chain is pruned. This is a
*necessary* condition for visibility (the projection of a 3D sightline is such a line), hence
the PVS never misses a visible room; it may include a few extra ones. Chains through floor
holes (vertical portals) are never pruned.

Separability is decided exactly: if a separating oriented line exists, one also exists through
two of the endpoints (slide it until it touches one, rotate until it touches a second), so it
suffices to test the lines through every pair of endpoints, in both orientations.
"""

from __future__ import annotations

import numpy as np

from dve.interest_mgmt.building import Building

_TOL = 1e-9


def separable(left: np.ndarray, right: np.ndarray) -> bool:
    """Is there an oriented 2D line with all ``left`` points on its left, ``right`` on its right?"""
    pts = np.concatenate([left, right])
    sign = np.concatenate([np.ones(len(left)), -np.ones(len(right))])
    p, q = np.triu_indices(len(pts), 1)
    d = pts[q] - pts[p]
    length = np.hypot(d[:, 0], d[:, 1])
    keep = length > _TOL
    if not keep.any():
        return True
    p, d, length = p[keep], d[keep], length[keep]
    rel = pts[None, :, :] - pts[p][:, None, :]
    cross = (d[:, None, 0] * rel[..., 1] - d[:, None, 1] * rel[..., 0]) * sign[None]
    tol = 1e-7 * length[:, None] * (1.0 + np.abs(rel).max(axis=(1, 2)))[:, None]
    ok_forward = np.all(cross >= -tol, axis=1)
    ok_reverse = np.all(cross <= tol, axis=1)
    return bool(ok_forward.any() or ok_reverse.any())


def _portal_ends(building: Building, portal: int, from_low_side: bool) -> tuple[np.ndarray, ...]:
    """Ground-plane (left, right) ends of a wall portal crossed in the given direction."""
    axis = int(building.portal_axis[portal])
    other = 1 - axis
    lo, hi = building.portal_lo[portal], building.portal_hi[portal]
    plane = 0.5 * (lo[axis] + hi[axis])
    a, b = np.zeros(2), np.zeros(2)
    a[axis], b[axis] = plane, plane
    a[other], b[other] = lo[other], hi[other]
    direction = np.zeros(2)
    direction[axis] = 1.0 if from_low_side else -1.0
    rel = b - a
    b_is_left = direction[0] * rel[1] - direction[1] * rel[0] > 0
    return (b, a) if b_is_left else (a, b)


def compute_pvs(building: Building, max_depth: int | None = None) -> np.ndarray:
    """(r, r) bool: ``pvs[a, b]`` when room b may be visible from somewhere in room a.

    ``max_depth`` caps chain length (a cap makes the result *less* conservative, so the default
    is no cap: the separability test alone bounds the search).
    """
    n = building.n_rooms
    pvs = np.eye(n, dtype=bool)
    links: list[list[tuple[int, int, bool]]] = [[] for _ in range(n)]
    for k, (a, b) in enumerate(building.portal_rooms):
        links[a].append((k, int(b), True))
        links[b].append((k, int(a), False))
    limit = max_depth or n
    for source in range(n):
        stack: list[tuple[int, tuple[int, ...], list[np.ndarray], list[np.ndarray], bool]] = [
            (source, (source,), [], [], True)
        ]
        while stack:
            room, path, lefts, rights, prunable = stack.pop()
            if len(path) > limit:
                continue
            for portal, nxt, from_low in links[room]:
                if nxt in path:
                    continue
                vertical = building.portal_axis[portal] == 2
                still_prunable = prunable and not vertical
                if vertical:
                    new_l, new_r = lefts, rights
                else:
                    left, right = _portal_ends(building, portal, from_low)
                    new_l, new_r = [*lefts, left], [*rights, right]
                    if still_prunable and not separable(np.array(new_l), np.array(new_r)):
                        continue
                pvs[source, nxt] = True
                stack.append((nxt, (*path, nxt), new_l, new_r, still_prunable))
    return pvs


def hop_reach(building: Building, hops: int) -> np.ndarray:
    """(r, r) bool: rooms at most ``hops`` portals apart (sound bends through doorways)."""
    step = building.adjacency() | np.eye(building.n_rooms, dtype=bool)
    reach = np.eye(building.n_rooms, dtype=bool)
    for _ in range(hops):
        reach = (reach.astype(np.uint8) @ step.astype(np.uint8)) > 0
    return reach
