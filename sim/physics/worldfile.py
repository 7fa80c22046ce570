"""Reading world files (TOML or JSON) into a :class:`World`, with field-level validation.

The format is described in ``WORLD_FORMAT.md`` next to this module. Every problem is
reported as :class:`WorldFileError` naming the file and the field (``bodies[3].position``),
so an author can fix the file without reading this code.
"""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import InitVar, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from dve.sim.errors import MeshError, SimError, WorldFileError
from dve.sim.physics import shapes
from dve.sim.physics.boundary import Boundary, default_boundary
from dve.sim.physics.mesh import TriangleMesh, load_mesh
from dve.sim.physics.world import ALL_GROUPS, BodyKind, World

FORMAT = "dve-world/1"
_KINDS = {"static": BodyKind.STATIC, "dynamic": BodyKind.DYNAMIC, "kinematic": BodyKind.KINEMATIC}
_SHAPES = ("sphere", "box", "capsule", "plane", "mesh")
#: A material's values where the file gives none. Rolling resistance 0.01 is a hard ball or
#: tyre on a hard floor (WORLD_FORMAT.md), so round bodies in any world come to rest.
_DEFAULT_MATERIAL = {"density": 1000.0, "restitution": 0.0, "friction": 0.5,
                     "rolling_resistance": 0.01}


@dataclass(frozen=True)
class Room:
    """An axis-aligned region of space with a name (read by interest management)."""

    name: str
    min: np.ndarray
    max: np.ndarray


@dataclass(frozen=True)
class Portal:
    """A rectangular opening (doorway) joining two rooms."""

    name: str
    rooms: tuple[str, str]
    center: np.ndarray
    normal: np.ndarray
    width: float
    height: float


@dataclass
class LoadedWorld:
    """A world built from a file, plus the parts of the file the simulation does not use."""

    world: World
    name: str
    source: str
    rooms: list[Room] = field(default_factory=list)
    portals: list[Portal] = field(default_factory=list)
    bodies: dict[str, int] = field(default_factory=dict)  # body name -> entity id
    #: The file's ``[boundary]``; None derives :attr:`boundary` from the world's extent.
    given_boundary: InitVar[Boundary | None] = None
    #: What a body must stay inside to remain in the world.
    boundary: Boundary = field(init=False)

    def __post_init__(self, given_boundary: Boundary | None) -> None:
        self.boundary = given_boundary if given_boundary is not None else default_boundary(
            self.world, ((r.min, r.max) for r in self.rooms))


class _Reader:
    """Typed access to one table of the file; every failure names the file and field."""

    def __init__(self, source: str, where: str, table: Any) -> None:
        self.source = source
        self.where = where
        if not isinstance(table, dict):
            self.fail("", f"expected a table, got {type(table).__name__}")
        self.table: dict[str, Any] = table

    def fail(self, key: str, problem: str) -> None:
        name = f"{self.where}.{key}" if self.where and key else (self.where or key)
        raise WorldFileError(self.source, name, problem)

    def has(self, key: str) -> bool:
        return key in self.table

    def number(self, key: str, default: float | None = None, *, positive: bool = False,
               non_negative: bool = False) -> float:
        if key not in self.table:
            if default is None:
                self.fail(key, "missing")
            return float(default)  # type: ignore[arg-type]
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, int | float):
            self.fail(key, f"expected a number, got {v!r}")
        if not math.isfinite(v):
            self.fail(key, f"must be finite, got {v!r}")
        if positive and v <= 0:
            self.fail(key, f"must be positive, got {v!r}")
        if non_negative and v < 0:
            self.fail(key, f"must not be negative, got {v!r}")
        return float(v)

    def integer(self, key: str, default: int) -> int:
        v = self.table.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"expected an integer, got {v!r}")
        return int(v)

    def text(self, key: str, default: str | None = None, choices: tuple[str, ...] = ()) -> str:
        v = self.table.get(key, default)
        if v is None:
            self.fail(key, "missing")
        if not isinstance(v, str):
            self.fail(key, f"expected a string, got {v!r}")
        if choices and v not in choices:
            self.fail(key, f"must be one of {', '.join(choices)}; got {v!r}")
        return v  # type: ignore[return-value]

    def vector(self, key: str, size: int, default: tuple[float, ...] | None = None) -> np.ndarray:
        if key not in self.table:
            if default is None:
                self.fail(key, "missing")
            return np.array(default, dtype=float)
        v = self.table[key]
        if (not isinstance(v, list) or len(v) != size
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)):
            self.fail(key, f"expected a list of {size} numbers, got {v!r}")
        arr = np.array(v, dtype=float)
        if not np.all(np.isfinite(arr)):
            self.fail(key, f"must be finite (no NaN or inf), got {v!r}")
        return arr

    def table_list(self, key: str) -> list[Any]:
        v = self.table.get(key, [])
        if not isinstance(v, list):
            self.fail(key, "expected a list of tables")
        return v


def _parse_bytes(raw: bytes, source: str) -> dict[str, Any]:
    try:
        if source.endswith(".json"):
            data = json.loads(raw.decode("utf-8"))
        else:
            data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        kind = "JSON" if source.endswith(".json") else "TOML"
        raise WorldFileError(source, "", f"not valid {kind}: {exc}") from exc
    if not isinstance(data, dict):
        raise WorldFileError(source, "", "the top level is not a table/object")
    return data


def _materials(top: _Reader) -> dict[str, dict[str, float]]:
    mats: dict[str, dict[str, float]] = {}
    table = top.table.get("materials", {})
    if not isinstance(table, dict):
        top.fail("materials", "expected a table of materials")
    for name, spec in table.items():
        r = _Reader(top.source, f"materials.{name}", spec)
        mats[name] = {
            "density": r.number("density", _DEFAULT_MATERIAL["density"], positive=True),
            "restitution": r.number("restitution", 0.0, non_negative=True),
            "friction": r.number("friction", 0.5, non_negative=True),
            "rolling_resistance": r.number("rolling_resistance",
                                           _DEFAULT_MATERIAL["rolling_resistance"],
                                           non_negative=True),
        }
        for key in ("restitution", "rolling_resistance"):
            if mats[name][key] > 1.0:
                r.fail(key, "must be at most 1")
    return mats


def _meshes(top: _Reader, base: Path | None) -> dict[str, TriangleMesh]:
    out: dict[str, TriangleMesh] = {}
    table = top.table.get("meshes", {})
    if not isinstance(table, dict):
        top.fail("meshes", "expected a table of meshes")
    for name, spec in table.items():
        r = _Reader(top.source, f"meshes.{name}", spec)
        rel = r.text("file")
        path = Path(rel) if base is None else base / rel
        try:
            out[name] = load_mesh(path, r.number("scale", 1.0, positive=True))
        except MeshError as exc:
            r.fail("file", str(exc))
    return out


def _shape(r: _Reader, meshes: dict[str, TriangleMesh]) -> shapes.Shape:
    kind = r.text("shape", choices=_SHAPES)
    try:
        if kind == "sphere":
            return shapes.sphere(r.number("radius", positive=True))
        if kind == "capsule":
            return shapes.capsule(r.number("radius", positive=True),
                                  r.number("half_length", non_negative=True))
        if kind == "box":
            he = r.vector("half_extents", 3)
            if np.any(he <= 0):
                r.fail("half_extents", f"must all be positive, got {he.tolist()}")
            return shapes.box(he)
        if kind == "plane":
            return shapes.plane()
        mesh_name = r.text("mesh")
        if mesh_name not in meshes:
            r.fail("mesh", f"unknown mesh {mesh_name!r} (declare it under [meshes])")
        return shapes.mesh(meshes[mesh_name])
    except SimError as exc:
        if isinstance(exc, WorldFileError):
            raise
        r.fail("shape", str(exc))
        raise  # unreachable; keeps type checkers calm


def _add_body(world: World, r: _Reader, mats: dict[str, dict[str, float]],
              meshes: dict[str, TriangleMesh]) -> int:
    shape = _shape(r, meshes)
    default_kind = "static" if shape.type in shapes.STATIC_ONLY else "dynamic"
    kind = _KINDS[r.text("kind", default_kind, choices=tuple(_KINDS))]
    if kind == BodyKind.DYNAMIC and shape.type in shapes.STATIC_ONLY:
        r.fail("kind", f"a {shape.type.name.lower()} cannot be dynamic")
    mat_name = r.text("material", "")
    if mat_name and mat_name not in mats:
        r.fail("material", f"unknown material {mat_name!r}")
    mat = mats.get(mat_name, _DEFAULT_MATERIAL)
    q = r.vector("orientation", 4, (0.0, 0.0, 0.0, 1.0))
    if abs(np.linalg.norm(q) - 1.0) > 1e-3:
        r.fail("orientation", f"must be a unit quaternion [x, y, z, w], got {q.tolist()}")
    mass = r.number("mass", 1.0, positive=True) if r.has("mass") else None
    return world.add_body(
        shape,
        r.vector("position", 3),
        q,
        kind=kind,
        density=r.number("density", mat["density"], positive=True),
        mass=mass,
        restitution=r.number("restitution", mat["restitution"], non_negative=True),
        friction=r.number("friction", mat["friction"], non_negative=True),
        rolling_resistance=r.number("rolling_resistance", mat["rolling_resistance"],
                                    non_negative=True),
        linear_velocity=r.vector("velocity", 3, (0.0, 0.0, 0.0)),
        angular_velocity=r.vector("angular_velocity", 3, (0.0, 0.0, 0.0)),
        group=r.integer("group", 1),
        mask=r.integer("mask", ALL_GROUPS),
        owner=r.integer("owner", -1),
        name=r.text("name") if r.has("name") else None,
    )


def _rooms_and_portals(top: _Reader) -> tuple[list[Room], list[Portal]]:
    rooms: list[Room] = []
    for i, spec in enumerate(top.table_list("rooms")):
        r = _Reader(top.source, f"rooms[{i}]", spec)
        lo, hi = r.vector("min", 3), r.vector("max", 3)
        if np.any(hi <= lo):
            r.fail("max", "must be greater than min on every axis")
        rooms.append(Room(r.text("name"), lo, hi))
    names = {room.name for room in rooms}
    if len(names) != len(rooms):
        top.fail("rooms", "room names must be unique")
    portals: list[Portal] = []
    for i, spec in enumerate(top.table_list("portals")):
        r = _Reader(top.source, f"portals[{i}]", spec)
        pair = r.table.get("rooms")
        if not (isinstance(pair, list) and len(pair) == 2 and all(p in names for p in pair)):
            r.fail("rooms", f"must name two declared rooms, got {pair!r}")
        normal = r.vector("normal", 3)
        if np.linalg.norm(normal) < 1e-9:
            r.fail("normal", "must not be zero")
        portals.append(Portal(r.text("name"), (pair[0], pair[1]), r.vector("center", 3),
                              normal / np.linalg.norm(normal), r.number("width", positive=True),
                              r.number("height", positive=True)))
    return rooms, portals


def _boundary(top: _Reader, world: World) -> Boundary | None:
    """The file's ``[boundary]`` (None without one: LoadedWorld derives it); every body must
    start inside it."""
    if not top.has("boundary"):
        return None
    r = _Reader(top.source, "boundary", top.table["boundary"])
    boundary = Boundary(r.vector("min", 3), r.vector("max", 3))
    if np.any(boundary.max <= boundary.min):
        r.fail("max", "must be greater than min on every axis")
    outside = np.flatnonzero(boundary.outside(world.position))
    if outside.shape[0]:  # rows are the file's bodies in order: nothing was removed yet
        top.fail(f"bodies[{outside[0]}].position",
                 f"{world.position[outside[0]].tolist()} lies outside the boundary "
                 f"{boundary.describe()}")
    return boundary


def parse_world(raw: bytes, source: str, base: Path | None = None) -> LoadedWorld:
    """Build a world from file contents; ``source`` names the file in error messages."""
    top = _Reader(source, "", _parse_bytes(raw, source))
    fmt = top.text("format", FORMAT)
    if fmt != FORMAT:
        top.fail("format", f"unsupported format {fmt!r}, expected {FORMAT!r}")
    world = World(gravity=top.vector("gravity", 3, (0.0, 0.0, -9.81)))
    mats = _materials(top)
    meshes = _meshes(top, base)
    bodies: dict[str, int] = {}
    for i, spec in enumerate(top.table_list("bodies")):
        r = _Reader(source, f"bodies[{i}]", spec)
        body_id = _add_body(world, r, mats, meshes)
        if r.has("name"):
            if r.table["name"] in bodies:
                r.fail("name", f"duplicate body name {r.table['name']!r}")
            bodies[r.table["name"]] = body_id
    rooms, portals = _rooms_and_portals(top)
    return LoadedWorld(world, top.text("name", Path(source).stem), source, rooms, portals, bodies,
                       _boundary(top, world))


def load_world(path: str | Path) -> LoadedWorld:
    """Load a ``.toml`` or ``.json`` world file; mesh paths are relative to its folder."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise WorldFileError(str(path), "", f"cannot read: {exc.strerror}") from exc
    return parse_world(raw, str(path), path.parent)


def load_default_world() -> LoadedWorld:
    """The world shipped inside the package (``sim/data/default_world.toml``)."""
    data = resources.files("dve.sim") / "data"
    with resources.as_file(data) as folder:
        return load_world(Path(folder) / "default_world.toml")
