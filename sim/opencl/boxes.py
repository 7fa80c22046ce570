"""Device box contacts: sphere-box, box-plane and box-box (SAT on all 15 axes, clipped
face manifold of up to four points, or the edge-edge contact).

The kernels write fixed candidate slots per pair; the host flattens them in the numpy
reference's order (``narrow_box.box_box`` emits all face-manifold pairs before the
edge-edge pairs), so the contact list has the same rows, features and order.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from dve.sim.physics.contacts import Contacts

if TYPE_CHECKING:
    from dve.sim.opencl.backend import OpenCLBackend

SLOTS = 8  # candidate points per box pair (clipping keeps at most 8, reduction 4)


def sphere_box(dev: OpenCLBackend, a: np.ndarray, b: np.ndarray, pos: np.ndarray,
               rot: np.ndarray, dims: np.ndarray, margin: np.ndarray) -> Contacts:
    """Spheres ``a`` against boxes ``b`` (world rows): ``round_vs_convex`` with ``box_closest``."""
    m = a.shape[0]
    if m == 0:
        return Contacts.empty()
    depth, normal, point = dev.scratch(m), dev.scratch(3 * m), dev.scratch(3 * m)
    valid = dev.scratch(m, np.int8)
    dev.launch("sphere_box", m, dev.buffer(a, np.int32), dev.buffer(b, np.int32),
               dev.buffer(pos), dev.buffer(rot), dev.buffer(dims), dev.buffer(margin),
               depth, normal, point, valid, np.int32(m))
    out = [np.empty(m), np.empty((m, 3)), np.empty((m, 3)), np.empty(m, np.int8)]
    for host, buf in zip(out, (depth, normal, point, valid), strict=True):
        dev.read(host, buf)
    keep = out[3].astype(bool)
    return Contacts(a[keep], b[keep], out[2][keep], out[1][keep], out[0][keep],
                    np.zeros(int(keep.sum()), np.int64))


def box_box(dev: OpenCLBackend, a: np.ndarray, b: np.ndarray, pos: np.ndarray,
            rot: np.ndarray, dims: np.ndarray, margin: np.ndarray) -> Contacts:
    """Box pairs ``(a, b)`` (world rows): the device twin of ``narrow_box.box_box``."""
    m = a.shape[0]
    if m == 0:
        return Contacts.empty()
    kind, normal = dev.scratch(m, np.int8), dev.scratch(3 * m)
    point, depth = dev.scratch(3 * SLOTS * m), dev.scratch(SLOTS * m)
    valid, feature = dev.scratch(SLOTS * m, np.int8), dev.scratch(SLOTS * m, np.int64)
    dev.launch("box_box", m, dev.buffer(a, np.int32), dev.buffer(b, np.int32),
               dev.buffer(pos), dev.buffer(rot), dev.buffer(dims), dev.buffer(margin),
               kind, normal, point, depth, valid, feature, np.int32(m))
    host = {"kind": np.empty(m, np.int8), "normal": np.empty((m, 3)),
            "point": np.empty((m, SLOTS, 3)), "depth": np.empty((m, SLOTS)),
            "valid": np.empty((m, SLOTS), np.int8), "feature": np.empty((m, SLOTS), np.int64)}
    for name, buf in (("kind", kind), ("normal", normal), ("point", point), ("depth", depth),
                      ("valid", valid), ("feature", feature)):
        dev.read(host[name], buf)
    valid_h = host["valid"].astype(bool)
    parts = []
    for code in (1, 2):  # face manifolds first, then edge contacts, as the reference
        rows, cols = np.nonzero(valid_h & (host["kind"] == code)[:, None])
        parts.append(Contacts(a[rows], b[rows], host["point"][rows, cols], host["normal"][rows],
                              host["depth"][rows, cols], host["feature"][rows, cols]))
    return Contacts.concat(parts)


def box_plane(dev: OpenCLBackend, a: np.ndarray, b: np.ndarray, pos: np.ndarray,
              rot: np.ndarray, dims: np.ndarray, margin: np.ndarray) -> Contacts:
    """Boxes ``a`` against planes ``b`` (world rows): the device twin of
    ``narrow_box.box_plane`` (corner ``k`` is feature ``k``)."""
    m = a.shape[0]
    if m == 0:
        return Contacts.empty()
    normal, point = dev.scratch(3 * m), dev.scratch(3 * SLOTS * m)
    depth, valid = dev.scratch(SLOTS * m), dev.scratch(SLOTS * m, np.int8)
    dev.launch("box_plane", m, dev.buffer(a, np.int32), dev.buffer(b, np.int32),
               dev.buffer(pos), dev.buffer(rot), dev.buffer(dims), dev.buffer(margin),
               normal, point, depth, valid, np.int32(m))
    host = [np.empty((m, 3)), np.empty((m, SLOTS, 3)), np.empty((m, SLOTS)),
            np.empty((m, SLOTS), np.int8)]
    for out, buf in zip(host, (normal, point, depth, valid), strict=True):
        dev.read(out, buf)
    rows, cols = np.nonzero(host[3])
    return Contacts(a[rows], b[rows], host[1][rows, cols], host[0][rows], host[2][rows, cols],
                    cols.astype(np.int64))
