"""What the page needs to know once: the static world, and what each entity looks like.

Entity State PDUs from dve's server carry the DIS entity kind (platform, lifeform,
cultural feature) and the marking, but no shape, appearance bits or variable parameters.
The shape comes from the world file instead: the server numbers world bodies ``id + 1``, so
an entity number inside the file's body range is that body (crate, ball, barrel, wall, the
ramp mesh). Bodies the server adds per session are lifeforms (an avatar capsule named after
its client, hands ``NAME-hand1``/``-hand2`` with NAME cut to 6 letters, so the digit falls
off the 11-character marking of a 6-letter name) or platforms (haptic tools, ``tool``) with the
server's fixed sizes. Anything else (a world the viewer was not given) is drawn as a small
box of its kind.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dve.client.console.view import marking_text
from dve.client.remote import SERVER_OWNED, key_to_id
from dve.client.world import LocalWorld
from dve.protocol.enums import EntityKind
from dve.protocol.session_bodies import AVATAR_HALF_LENGTH, AVATAR_RADIUS, HAND_RADIUS, TOOL_RADIUS
from dve.sim import quat
from dve.sim.physics import shapes
from dve.sim.physics.shapes import Shape, ShapeType
from dve.sim.physics.world import BodyKind

TOOL_MARKING = b"tool"
HAND_MARK = b"-hand"
_SHAPE_NAMES = {ShapeType.SPHERE: "sphere", ShapeType.CAPSULE: "capsule",
                ShapeType.BOX: "box", ShapeType.PLANE: "plane", ShapeType.MESH: "mesh"}
_DYNAMIC_CATEGORY = {ShapeType.BOX: "crate", ShapeType.SPHERE: "ball",
                     ShapeType.CAPSULE: "barrel"}
_SESSION_SHAPES = {
    "avatar": {"type": "capsule", "radius": AVATAR_RADIUS, "half_length": AVATAR_HALF_LENGTH},
    "hand": {"type": "sphere", "radius": HAND_RADIUS},
    "tool": {"type": "sphere", "radius": TOOL_RADIUS},
}
_UNKNOWN_SHAPE = {"type": "box", "half_extents": [0.25, 0.25, 0.25]}


def _shape(shape_type: int, dims: np.ndarray, mesh: int) -> dict[str, Any]:
    kind = ShapeType(shape_type)
    out: dict[str, Any] = {"type": _SHAPE_NAMES[kind]}
    if kind == ShapeType.SPHERE:
        out["radius"] = float(dims[0])
    elif kind == ShapeType.CAPSULE:
        out["radius"], out["half_length"] = float(dims[0]), float(dims[1])
    elif kind == ShapeType.BOX:
        out["half_extents"] = [float(v) for v in dims]
    elif kind == ShapeType.MESH:
        out["mesh"] = str(mesh)
    return out


def _category(shape_type: int, kind: int) -> str:
    if kind == BodyKind.STATIC:
        return "ground" if shape_type == ShapeType.PLANE else "static"
    if kind == BodyKind.KINEMATIC:
        return "kinematic"
    return _DYNAMIC_CATEGORY.get(ShapeType(shape_type), "dynamic")


def session_category(marking: bytes, kind: int) -> str | None:
    """What a body outside the world file is, from its kind and the name the server gave it;
    None when it is none of the server's session bodies."""
    if kind == EntityKind.LIFE_FORM:
        return "hand" if HAND_MARK in marking[1:] else "avatar"
    if kind == EntityKind.PLATFORM and marking == TOOL_MARKING:
        return "tool"
    return None


@dataclass(frozen=True)
class RosterEntry:
    """One entity as the page draws it."""

    key: int
    marking: bytes
    owner: int
    category: str
    shape: dict[str, Any]
    #: The world file's name of the body (the 11-character marking cuts it), if known.
    name: str = ""

    def as_json(self) -> dict[str, Any]:
        ident = key_to_id(self.key)
        owner = ("server" if self.owner == SERVER_OWNED
                 else ":".join(map(str, key_to_id(self.owner)[:2])))
        marking = marking_text(self.marking)
        return {"id": ":".join(map(str, ident)), "marking": marking,
                "name": self.name or marking, "category": self.category,
                "shape": self.shape, "owner": owner}


class WorldScene:
    """The world file's bodies (shape, kind, mesh) by body id, and its static description."""

    def __init__(self, local: LocalWorld | None, cell_size: float) -> None:
        self.local = local
        self.cell_size = cell_size
        loaded = local.loaded if local is not None else None
        world = loaded.world if loaded is not None else None
        count = 0 if world is None else int(world.id.max(initial=-1)) + 1
        self.shape_type = np.full(count, -1, np.int8)
        self.dims = np.zeros((count, 3))
        self.kind = np.zeros(count, np.int8)
        self.mesh_index = np.full(count, -1, np.int32)
        self.meshes: list[Any] = []
        self.names = [""] * count
        if world is not None and count:
            for name, body in world.names.items():
                if 0 <= body < count:
                    self.names[body] = name
            ids = world.id
            self.shape_type[ids] = world.shape_type
            self.dims[ids] = world.shape_dims
            self.kind[ids] = world.kind
            self.mesh_index[ids] = world.mesh_index
            self.meshes = list(world.meshes)

    def extent(self) -> tuple[np.ndarray, np.ndarray] | None:
        """Bounds of the world's finite bodies, whole (a wall's ends, the ramp's far edge,
        not only their centres; planes are infinite), for framing the camera. Rooms are
        left out: the open yard is an interest-management area, not something to see."""
        loaded = self.local.loaded if self.local is not None else None
        if loaded is None:
            return None
        world = loaded.world
        finite = np.flatnonzero(world.shape_type != ShapeType.PLANE)
        if not len(finite):
            return None
        boxes = [self._body_box(world, row) for row in finite]
        return (np.min([lo for lo, _ in boxes], axis=0),
                np.max([hi for _, hi in boxes], axis=0))

    def _body_box(self, world: Any, row: int) -> tuple[np.ndarray, np.ndarray]:
        """A world body's axis-aligned box, turned as the body is."""
        kind, dims = ShapeType(int(world.shape_type[row])), world.shape_dims[row]
        rotation = quat.to_matrix(world.orientation[row])
        position = world.position[row]
        if kind == ShapeType.MESH:
            points = self.meshes[int(world.mesh_index[row])].mesh.vertices @ rotation.T
            return position + points.min(axis=0), position + points.max(axis=0)
        if kind == ShapeType.SPHERE:
            half = np.full(3, dims[0])
        elif kind == ShapeType.CAPSULE:
            half = np.abs(rotation) @ np.array([0.0, 0.0, dims[1]]) + dims[0]
        else:
            half = np.abs(rotation) @ np.asarray(dims[:3], float)
        return position - half, position + half

    def centre(self) -> np.ndarray:
        """Where an observer looks by default: the middle of the world's bodies."""
        bounds = self.extent()
        if bounds is None:
            return np.zeros(3)
        middle = (bounds[0] + bounds[1]) / 2
        return np.array([middle[0], middle[1], 0.0])

    def entry(self, key: int, marking: bytes, owner: int, kind: int) -> RosterEntry:
        """How entity ``key`` looks: its world body, else a session body, else a small box."""
        body = (key & 0xFFFF) - 1
        if 0 <= body < len(self.shape_type) and self.shape_type[body] >= 0:
            return RosterEntry(key, marking, owner,
                               _category(int(self.shape_type[body]), int(self.kind[body])),
                               _shape(int(self.shape_type[body]), self.dims[body],
                                      int(self.mesh_index[body])), self.names[body])
        category = session_category(marking, kind)
        if category is not None:
            return RosterEntry(key, marking, owner, category, _SESSION_SHAPES[category])
        static = kind == EntityKind.CULTURAL_FEATURE
        return RosterEntry(key, marking, owner, "static" if static else "dynamic", _UNKNOWN_SHAPE)

    def sim_shape(self, shape: dict[str, Any]) -> Shape:
        """The sim shape a roster shape describes (for distance queries)."""
        kind = shape["type"]
        if kind == "sphere":
            return shapes.sphere(shape["radius"])
        if kind == "capsule":
            return shapes.capsule(shape["radius"], shape["half_length"])
        if kind == "box":
            return shapes.box(shape["half_extents"])
        if kind == "plane":
            return shapes.plane()
        return shapes.mesh(self.meshes[int(shape["mesh"])].mesh)

    def bounding_radius(self, shape: dict[str, Any]) -> float:
        """Radius of a sphere around the body's centre that holds it (planes: infinite)."""
        kind = shape["type"]
        if kind == "sphere":
            return float(shape["radius"])
        if kind == "capsule":
            return float(shape["radius"] + shape["half_length"])
        if kind == "box":
            return float(np.linalg.norm(shape["half_extents"]))
        if kind == "plane":
            return float("inf")
        vertices = self.meshes[int(shape["mesh"])].mesh.vertices
        return float(np.linalg.norm(vertices, axis=1).max())

    def description(self) -> dict[str, Any]:
        """The static world as one JSON-ready message: rooms, portals, mesh geometry."""
        loaded = self.local.loaded if self.local is not None else None
        bounds = self.extent()
        meshes = {str(i): {"vertices": instance.mesh.vertices.astype(np.float32).ravel().tolist(),
                           "faces": instance.mesh.faces.astype(np.int32).ravel().tolist()}
                  for i, instance in enumerate(self.meshes) if instance is not None}
        rooms = [] if loaded is None else [
            {"name": r.name, "min": r.min.tolist(), "max": r.max.tolist()} for r in loaded.rooms]
        portals = [] if loaded is None else [
            {"name": p.name, "rooms": list(p.rooms), "center": p.center.tolist(),
             "normal": p.normal.tolist(), "width": p.width, "height": p.height}
            for p in loaded.portals]
        return {"type": "world", "name": loaded.name if loaded is not None else "",
                "note": self.local.note if self.local is not None else "no world yet",
                "cell_size": self.cell_size, "rooms": rooms, "portals": portals,
                "extent": None if bounds is None else [b.tolist() for b in bounds],
                "meshes": meshes}


class Roster:
    """The entity list the page's per-entity blocks follow (the feed versions it)."""

    def __init__(self) -> None:
        self.keys = np.zeros(0, np.int64)
        self.marking = np.zeros(0, "S11")
        self.owner = np.zeros(0, np.int64)
        self.kind = np.zeros(0, np.int16)
        self.entries: list[RosterEntry] = []
        self.categories = np.zeros(0, "U9")
        self.bounds = np.zeros(0)  # bounding radius of each row's shape

    def update(self, scene: WorldScene, keys: np.ndarray, marking: np.ndarray,
               owner: np.ndarray, kind: np.ndarray) -> bool:
        """Adopt the frame's rows; True when anything differs."""
        if (np.array_equal(keys, self.keys) and np.array_equal(marking, self.marking)
                and np.array_equal(owner, self.owner) and np.array_equal(kind, self.kind)):
            return False
        self.keys, self.marking = keys.copy(), marking.copy()
        self.owner, self.kind = owner.copy(), kind.copy()
        self.entries = [scene.entry(*row) for row in zip(keys.tolist(), marking.tolist(),
                                                         owner.tolist(), kind.tolist(),
                                                         strict=True)]
        self.categories = np.array([e.category for e in self.entries], "U9")
        self.bounds = np.array([scene.bounding_radius(e.shape) for e in self.entries])
        return True

    def message(self, version: int) -> dict[str, Any]:
        return {"type": "roster", "version": version,
                "entities": [entry.as_json() for entry in self.entries]}
