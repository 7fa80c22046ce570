"""The world: every body as one row of a set of numpy arrays (struct of arrays).

The rows, their ids and the swap-remove are a :class:`~dve.sim.table.RowTable` (``table``)
on which the physics registers its columns as one group: other subsystems (dead reckoning, a
server's metadata) register theirs on the same table and stay row-aligned for free. Rows are
dense (``0 .. count-1``) so the hot path can slice ``[:count]`` and stay vectorized. Entity ids
are handed out once and never reused. Removing a body moves the last row into the hole, which
changes one row index but no id.
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntEnum
from typing import Any

import numpy as np

from dve.sim import quat
from dve.sim.errors import BodyError, ShapeError, UnknownBodyError
from dve.sim.physics.mass import mass_properties, scale_to_mass
from dve.sim.physics.mesh import MeshInstance, TriangleMesh
from dve.sim.physics.shapes import STATIC_ONLY, Shape, ShapeType
from dve.sim.table import Column, ColumnSpec, RowTable


class BodyKind(IntEnum):
    """How a body moves: not at all, by the solver, or as the caller dictates."""

    STATIC = 0
    DYNAMIC = 1
    KINEMATIC = 2


#: The kinds as plain ints, for comparisons with the ``kind`` column in per-step code: numpy
#: compares an int8 array with an IntEnum member several times slower than with an int.
STATIC, DYNAMIC, KINEMATIC = int(BodyKind.STATIC), int(BodyKind.DYNAMIC), int(BodyKind.KINEMATIC)

ALL_GROUPS = 0xFFFFFFFF

#: The physics column group: name -> (dtype, per-row shape, default fill).
_FIELDS: dict[str, ColumnSpec] = {
    "shape_type": (np.int8, (), 0),
    "shape_dims": (np.float64, (3,), 0.0),
    "mesh_index": (np.int32, (), -1),
    "position": (np.float64, (3,), 0.0),
    "orientation": (np.float64, (4,), quat.IDENTITY),
    "linear_velocity": (np.float64, (3,), 0.0),
    "angular_velocity": (np.float64, (3,), 0.0),
    "mass": (np.float64, (), 0.0),
    "inv_mass": (np.float64, (), 0.0),
    "inertia": (np.float64, (3,), 0.0),  # principal, body frame
    "inv_inertia": (np.float64, (3,), 0.0),
    "restitution": (np.float64, (), 0.0),
    "friction": (np.float64, (), 0.5),
    "rolling_resistance": (np.float64, (), 0.0),
    "kind": (np.int8, (), BodyKind.STATIC),
    "awake": (np.bool_, (), True),
    "sleep_time": (np.float64, (), 0.0),
    "group": (np.uint32, (), 1),
    "mask": (np.uint32, (), ALL_GROUPS),
    "owner": (np.int64, (), -1),
    "target_position": (np.float64, (3,), 0.0),
    "target_orientation": (np.float64, (4,), quat.IDENTITY),
    "has_target": (np.bool_, (), False),
}


class World:
    """All bodies of one simulation, plus gravity, time and the solver's warm-start cache."""

    shape_type = Column("_physics")
    shape_dims = Column("_physics")
    mesh_index = Column("_physics")
    position = Column("_physics")
    orientation = Column("_physics")
    linear_velocity = Column("_physics")
    angular_velocity = Column("_physics")
    mass = Column("_physics")
    inv_mass = Column("_physics")
    inertia = Column("_physics")
    inv_inertia = Column("_physics")
    restitution = Column("_physics")
    friction = Column("_physics")
    rolling_resistance = Column("_physics")
    kind = Column("_physics")
    awake = Column("_physics")
    sleep_time = Column("_physics")
    group = Column("_physics")
    mask = Column("_physics")
    owner = Column("_physics")
    target_position = Column("_physics")
    target_orientation = Column("_physics")
    has_target = Column("_physics")

    def __init__(self, capacity: int = 64, gravity: Sequence[float] = (0.0, 0.0, -9.81)) -> None:
        self.table = RowTable(capacity)
        self._physics = self.table.register("physics", _FIELDS)
        self.gravity = np.asarray(gravity, dtype=float).reshape(3)
        self.time = 0.0
        self.meshes: list[MeshInstance | None] = []
        self.static_version = 0  # bumped whenever static geometry changes
        self.contact_cache: Any = None  # owned by the solver (warm starting, events)
        self.names: dict[str, int] = {}

    # ------------------------------------------------------------------ storage
    @property
    def count(self) -> int:
        return self.table.count

    @property
    def capacity(self) -> int:
        return self.table.capacity

    @property
    def id(self) -> np.ndarray:
        """Entity id of every row."""
        return self.table.ids

    @property
    def _cols(self) -> dict[str, np.ndarray]:
        """Full-capacity storage of every column, ids included (tests take snapshots)."""
        return {"id": self.table._id, **self._physics.storage}

    def __len__(self) -> int:
        return self.count

    def rows(self, ids: int | Sequence[int] | np.ndarray) -> np.ndarray:
        """Rows of the given entity ids; raises :class:`UnknownBodyError` for unknown ids."""
        ids = np.atleast_1d(np.asarray(ids, dtype=np.int64))
        rows = self.table.find(ids)
        if np.any(rows < 0):
            raise UnknownBodyError(f"no body with id {int(ids[np.argmax(rows < 0)])}")
        return rows

    def row(self, body_id: int) -> int:
        """Row of one entity id."""
        return int(self.rows(body_id)[0])

    def alive(self, ids: np.ndarray) -> np.ndarray:
        """Vectorized membership: which of ``ids`` are bodies of this world."""
        return self.table.alive(np.asarray(ids, dtype=np.int64))

    @property
    def next_id(self) -> int:
        """The id the next added body gets (ids are never reused)."""
        return self.table.next_id

    def __contains__(self, body_id: int) -> bool:
        return body_id in self.table

    # ------------------------------------------------------------------ adding
    def add_body(
        self,
        shape: Shape,
        position: Sequence[float] = (0.0, 0.0, 0.0),
        orientation: Sequence[float] | None = None,
        *,
        kind: BodyKind = BodyKind.DYNAMIC,
        density: float = 1000.0,
        mass: float | None = None,
        restitution: float = 0.0,
        friction: float = 0.5,
        rolling_resistance: float = 0.0,
        linear_velocity: Sequence[float] = (0.0, 0.0, 0.0),
        angular_velocity: Sequence[float] = (0.0, 0.0, 0.0),
        group: int = 1,
        mask: int = ALL_GROUPS,
        owner: int = -1,
        name: str | None = None,
    ) -> int:
        """Add one body and return its entity id."""
        mesh_index = -1
        if shape.type == ShapeType.MESH:
            if not isinstance(shape.mesh, TriangleMesh):
                raise ShapeError("mesh shape needs a TriangleMesh")
            q = quat.normalize(np.asarray(orientation if orientation is not None
                                          else quat.IDENTITY, dtype=float))
            self.meshes.append(MeshInstance(shape.mesh, np.asarray(position, float), q))
            mesh_index = len(self.meshes) - 1
        ids = self.add_bodies(
            np.array([shape.type]), np.array([shape.dims]), np.array([position], dtype=float),
            None if orientation is None else np.array([orientation], dtype=float),
            kind=kind, density=density, mass=None if mass is None else np.array([mass]),
            restitution=restitution, friction=friction, rolling_resistance=rolling_resistance,
            linear_velocity=np.array([linear_velocity], dtype=float),
            angular_velocity=np.array([angular_velocity], dtype=float),
            group=group, mask=mask, owner=owner, mesh_index=np.array([mesh_index]),
        )
        body_id = int(ids[0])
        if name is not None:
            self.names[name] = body_id
        return body_id

    def add_bodies(
        self,
        shape_type: np.ndarray,
        dims: np.ndarray,
        position: np.ndarray,
        orientation: np.ndarray | None = None,
        *,
        kind: BodyKind | np.ndarray = BodyKind.DYNAMIC,
        density: float | np.ndarray = 1000.0,
        mass: np.ndarray | None = None,
        restitution: float | np.ndarray = 0.0,
        friction: float | np.ndarray = 0.5,
        rolling_resistance: float | np.ndarray = 0.0,
        linear_velocity: np.ndarray | None = None,
        angular_velocity: np.ndarray | None = None,
        group: int | np.ndarray = 1,
        mask: int | np.ndarray = ALL_GROUPS,
        owner: int | np.ndarray = -1,
        mesh_index: np.ndarray | None = None,
    ) -> np.ndarray:
        """Add many bodies at once (arrays in, ids out); validates before touching state."""
        shape_type = np.atleast_1d(np.asarray(shape_type, dtype=np.int8))
        n = shape_type.shape[0]
        dims = np.asarray(dims, dtype=float).reshape(n, 3)
        position = np.asarray(position, dtype=float).reshape(n, 3)
        if orientation is None:
            orientation = np.broadcast_to(quat.IDENTITY, (n, 4))
        orientation = np.asarray(orientation, dtype=float).reshape(n, 4)
        kind_arr = np.broadcast_to(np.asarray(kind, dtype=np.int8), (n,))
        if not np.all(np.isfinite(position)) or not np.all(np.isfinite(orientation)):
            raise BodyError("body pose must be finite")
        qlen = np.linalg.norm(orientation, axis=1)
        if np.any(qlen < 1e-9):
            raise BodyError("orientation quaternion must not be zero")
        orientation = orientation / qlen[:, None]
        dynamic = kind_arr == BodyKind.DYNAMIC
        if np.any(dynamic & np.isin(shape_type, [int(s) for s in STATIC_ONLY])):
            raise BodyError("planes and meshes can only be static or kinematic")
        body_mass, inertia = mass_properties(shape_type, dims, density)
        if mass is not None:
            mass = np.broadcast_to(np.asarray(mass, dtype=float), (n,))
            if np.any(~np.isfinite(mass) | (mass <= 0.0)):
                raise BodyError(f"mass must be positive and finite, got {mass}")
            body_mass, inertia = scale_to_mass(body_mass, inertia, mass)
        elif np.any(dynamic & ~(np.asarray(density) > 0.0)):
            raise BodyError(f"density must be positive, got {density}")
        if not np.all(np.isfinite(rolling_resistance) & (np.asarray(rolling_resistance) >= 0.0)):
            raise BodyError(f"rolling resistance must be finite and >= 0, got {rolling_resistance}")
        moving_inv = np.where(dynamic, 1.0, 0.0)

        rows = self.table.add(n)  # every group's rows, at their fill values
        ids = self.table.ids[rows]
        c = self._physics.storage
        c["shape_type"][rows] = shape_type
        c["shape_dims"][rows] = dims
        c["mesh_index"][rows] = -1 if mesh_index is None else mesh_index
        c["position"][rows] = position
        c["orientation"][rows] = orientation
        c["linear_velocity"][rows] = 0.0 if linear_velocity is None else linear_velocity
        c["angular_velocity"][rows] = 0.0 if angular_velocity is None else angular_velocity
        c["mass"][rows] = np.where(dynamic, body_mass, 0.0)
        c["inv_mass"][rows] = moving_inv / np.where(dynamic, body_mass, 1.0)
        c["inertia"][rows] = np.where(dynamic[:, None], inertia, 0.0)
        c["inv_inertia"][rows] = moving_inv[:, None] / np.where(dynamic[:, None], inertia, 1.0)
        c["restitution"][rows] = restitution
        c["friction"][rows] = friction
        c["rolling_resistance"][rows] = rolling_resistance
        c["kind"][rows] = kind_arr
        c["group"][rows] = group
        c["mask"][rows] = mask
        c["owner"][rows] = owner
        if np.any(kind_arr == BodyKind.STATIC):
            self.static_version += 1
        return ids

    # ------------------------------------------------------------------ removing
    def remove(self, ids: int | Sequence[int] | np.ndarray) -> None:
        """Remove bodies; ids stay unique forever, the last rows move into the holes."""
        ids = np.unique(np.atleast_1d(np.asarray(ids, dtype=np.int64)))
        rows = self.rows(ids)
        if np.any(self.kind[rows] == BodyKind.STATIC):
            self.static_version += 1
        for r in self.mesh_index[rows]:
            if r >= 0:
                self.meshes[r] = None
        self.table.remove(rows)  # every group registered on the table alike
        self.names = {k: v for k, v in self.names.items() if v in self}

    # ------------------------------------------------------------------ driving
    def set_kinematic_target(
        self,
        ids: int | Sequence[int] | np.ndarray,
        position: np.ndarray,
        orientation: np.ndarray | None = None,
    ) -> None:
        """Ask kinematic bodies to arrive at a pose at the end of the next step.

        The step turns the target into a velocity, so the body sweeps through the
        contact solver as an infinitely heavy pusher instead of teleporting.
        """
        rows = self.rows(ids)
        if np.any(self.kind[rows] != BodyKind.KINEMATIC):
            raise BodyError("only kinematic bodies take pose targets")
        pos = np.asarray(position, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(pos)):
            raise BodyError("kinematic target must be finite")
        self.target_position[rows] = pos
        if orientation is None:
            self.target_orientation[rows] = self.orientation[rows]
        else:
            self.target_orientation[rows] = quat.normalize(
                np.asarray(orientation, dtype=float).reshape(-1, 4))
        self.has_target[rows] = True

    def wake(self, ids: int | Sequence[int] | np.ndarray) -> None:
        """Wake bodies up (the caller changed their velocity or moved them)."""
        rows = self.rows(ids)
        self.awake[rows] = True
        self.sleep_time[rows] = 0.0
