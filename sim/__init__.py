"""dve.sim: the authoritative rigid-body simulation core (pure library, no I/O, no clock).

Typical use::

    from dve.sim import load_default_world, step
    loaded = load_default_world()
    result = step(loaded.world, 1 / 60)
    for i in range(len(result.events)): ...
"""

from dve.sim.errors import (
    BodyError,
    MeshError,
    ShapeError,
    SimError,
    UnknownBodyError,
    WorldFileError,
)
from dve.sim.physics.events import CollisionEvents
from dve.sim.physics.shapes import Shape, ShapeType, box, capsule, mesh, plane, sphere
from dve.sim.physics.step import StepConfig, StepResult, step
from dve.sim.physics.world import BodyKind, World
from dve.sim.physics.worldfile import LoadedWorld, Portal, Room, load_default_world, load_world
from dve.sim.table import ColumnGroup, RowTable, TableError

__all__ = [
    "BodyError", "BodyKind", "CollisionEvents", "ColumnGroup", "LoadedWorld", "MeshError",
    "Portal", "Room", "RowTable", "Shape", "ShapeError", "ShapeType", "SimError", "StepConfig",
    "StepResult", "TableError", "UnknownBodyError", "World", "WorldFileError", "box", "capsule",
    "load_default_world", "load_world", "mesh", "plane", "sphere", "step",
]
