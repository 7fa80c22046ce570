"""Static triangle meshes: loading through trimesh and the per-instance AABB tree."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dve.sim import quat
from dve.sim.errors import MeshError
from dve.sim.physics.bvh import AABBTree


@dataclass(frozen=True)
class TriangleMesh:
    """Triangles in the mesh's own frame; counter-clockwise winding gives the outward normal."""

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64
    name: str = "mesh"

    def __post_init__(self) -> None:
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or self.faces.shape[0] == 0:
            raise MeshError(f"mesh {self.name!r} has no triangles")
        if not np.all(np.isfinite(self.vertices)):
            raise MeshError(f"mesh {self.name!r} has non-finite vertices")


def load_mesh(path: str | Path, scale: float = 1.0) -> TriangleMesh:
    """Read any format trimesh understands (glTF/GLB, OBJ, STL, PLY, ...) as one mesh."""
    import trimesh  # imported lazily: only worlds with meshes pay for it

    path = Path(path)
    if not path.is_file():
        raise MeshError(f"mesh file not found: {path}")
    try:
        loaded = trimesh.load(str(path), force="mesh")
    except Exception as exc:  # trimesh raises many unrelated types for bad files
        raise MeshError(f"cannot read mesh {path}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshError(f"mesh file {path} holds no triangles")
    return TriangleMesh(
        np.asarray(loaded.vertices, dtype=float) * float(scale),
        np.asarray(loaded.faces, dtype=np.int64),
        name=path.stem,
    )


class MeshInstance:
    """A mesh placed in the world: world-space triangles plus their tree, built once."""

    def __init__(self, mesh: TriangleMesh, position: np.ndarray, orientation: np.ndarray) -> None:
        self.mesh = mesh
        local = mesh.vertices[mesh.faces]  # (F, 3, 3)
        q = np.broadcast_to(orientation, (*local.shape[:2], 4))
        self.triangles = quat.rotate(q, local) + position
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        n = np.cross(e1, e2)
        length = np.linalg.norm(n, axis=1)
        keep = length > 1e-12  # degenerate slivers cannot give a contact normal
        self.triangles = self.triangles[keep]
        self.normals = n[keep] / length[keep, None]
        if self.triangles.shape[0] == 0:
            raise MeshError(f"mesh {mesh.name!r} has only degenerate triangles")
        self.tree = AABBTree(self.triangles.min(axis=1), self.triangles.max(axis=1))
