"""World model: struct-of-arrays storage, ids, mass properties, meshes, world files."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from dve.sim import (
    BodyError,
    BodyKind,
    ShapeError,
    UnknownBodyError,
    World,
    WorldFileError,
    load_default_world,
    load_world,
)
from dve.sim.physics import shapes
from dve.sim.physics.bvh import AABBTree
from dve.sim.physics.mass import mass_properties
from dve.sim.physics.mesh import MeshInstance, load_mesh
from dve.sim.physics.shapes import ShapeType


def test_capacity_doubles_and_ids_stay_stable() -> None:
    w = World(capacity=2)
    ids = [w.add_body(shapes.sphere(0.1), (i, 0, 0)) for i in range(5)]
    assert w.capacity == 8 and w.count == 5
    assert ids == [0, 1, 2, 3, 4]
    w.remove([1, 3])
    assert w.count == 3 and 1 not in w and 3 not in w
    for i in (0, 2, 4):
        assert w.position[w.row(i), 0] == i  # every survivor still holds its own data
    assert w.add_body(shapes.sphere(0.1)) == 5  # ids are never reused
    with pytest.raises(UnknownBodyError):
        w.row(3)


def test_bulk_add_matches_single_add() -> None:
    w = World()
    ids = w.add_bodies(np.full(3, ShapeType.BOX), np.ones((3, 3)), np.zeros((3, 3)),
                       density=500.0)
    assert list(ids) == [0, 1, 2]
    assert np.allclose(w.mass, 500.0 * 8.0)


def test_mass_properties_match_formulas() -> None:
    types = np.array([ShapeType.SPHERE, ShapeType.BOX, ShapeType.CAPSULE])
    dims = np.array([[0.5, 0, 0], [0.5, 1.0, 1.5], [0.2, 0.3, 0]])
    mass, inertia = mass_properties(types, dims, np.array([1000.0, 1000.0, 1000.0]))
    m_s = 1000 * 4 / 3 * np.pi * 0.125
    assert mass[0] == pytest.approx(m_s)
    assert inertia[0] == pytest.approx([0.4 * m_s * 0.25] * 3)
    m_b = 1000 * 1 * 2 * 3
    assert inertia[1] == pytest.approx(m_b / 12 * np.array([4 + 9, 1 + 9, 1 + 4]))
    r, h = 0.2, 0.3
    assert mass[2] == pytest.approx(1000 * (np.pi * r * r * 2 * h + 4 / 3 * np.pi * r**3))
    # Compare the capsule with a Monte-Carlo estimate of its inertia about z.
    rng = np.random.default_rng(0)
    p = rng.uniform([-r, -r, -h - r], [r, r, h + r], (400_000, 3))
    inside = np.hypot(p[:, 0], p[:, 1]) ** 2 + np.maximum(np.abs(p[:, 2]) - h, 0) ** 2 <= r * r
    izz = mass[2] * np.mean(p[inside, 0] ** 2 + p[inside, 1] ** 2)
    ixx = mass[2] * np.mean(p[inside, 1] ** 2 + p[inside, 2] ** 2)
    assert inertia[2, 2] == pytest.approx(izz, rel=0.02)
    assert inertia[2, 0] == pytest.approx(ixx, rel=0.02)


def test_invalid_bodies_are_rejected() -> None:
    w = World()
    with pytest.raises(ShapeError):
        shapes.sphere(-1.0)
    with pytest.raises(BodyError):
        w.add_body(shapes.plane(), kind=BodyKind.DYNAMIC)
    with pytest.raises(BodyError):
        w.add_body(shapes.sphere(1.0), mass=-2.0)
    with pytest.raises(BodyError):
        w.add_body(shapes.sphere(1.0), (np.nan, 0, 0))


def test_aabb_tree_query_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    lo = rng.uniform(-10, 10, (300, 3))
    hi = lo + rng.uniform(0.01, 1.0, (300, 3))
    tree = AABBTree(lo, hi)
    qlo = rng.uniform(-10, 10, (50, 3))
    qhi = qlo + rng.uniform(0.1, 3.0, (50, 3))
    qi, prim = tree.query(qlo, qhi)
    got = set(zip(qi.tolist(), prim.tolist(), strict=True))
    brute = np.all((qlo[:, None] <= hi[None]) & (qhi[:, None] >= lo[None]), axis=2)
    assert got == set(zip(*np.nonzero(brute), strict=True))


@pytest.mark.parametrize("ext", ["obj", "stl", "ply", "glb"])
def test_mesh_loads_from_several_formats(tmp_path: Path, ext: str) -> None:
    box = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    path = tmp_path / f"box.{ext}"
    box.export(str(path))
    mesh = load_mesh(path)
    inst = MeshInstance(mesh, np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]))
    assert inst.triangles.shape == (12, 3, 3)
    assert np.allclose(inst.tree.bounds[0], [-1, -0.5, -0.25])
    centroid = inst.triangles.mean(axis=1)
    assert np.all(np.einsum("ij,ij->i", inst.normals, centroid) > 0)  # outward winding


def test_default_world_has_building_ramp_and_props() -> None:
    loaded = load_default_world()
    w = loaded.world
    dynamic = w.kind == BodyKind.DYNAMIC
    assert 24 <= dynamic.sum() <= 60
    assert {r.name for r in loaded.rooms} >= {"hall", "kitchen", "study"}
    assert len(loaded.portals) >= 2
    assert any(p.rooms == ("hall", "kitchen") for p in loaded.portals)
    assert len(w.meshes) == 1 and "ramp" in loaded.bodies
    assert np.all(w.mass[dynamic] > 0)


def _write(tmp_path: Path, text: str, name: str = "w.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


@pytest.mark.parametrize(
    ("body", "field", "words"),
    [
        ('{ shape = "sphere", radius = 1, position = [nan, 0, 0] }', "bodies[0].position",
         "finite"),
        ('{ shape = "sphere", radius = 1, position = [0, 0, 0], mass = -3 }', "bodies[0].mass",
         "positive"),
        ('{ shape = "mesh", mesh = "rock", position = [0, 0, 0] }', "meshes.rock.file",
         "not found"),
        ('{ shape = "cone", position = [0, 0, 0] }', "bodies[0].shape", "one of"),
        ('{ shape = "box", half_extents = [1, 1], position = [0, 0, 0] }',
         "bodies[0].half_extents", "3 numbers"),
        ('{ shape = "sphere", radius = 1, position = [0, 0, 0], material = "gold" }',
         "bodies[0].material", "unknown material"),
    ],
)
def test_broken_world_files_name_file_and_field(tmp_path: Path, body: str, field: str,
                                                words: str) -> None:
    meshes = '[meshes.rock]\nfile = "rock.stl"\n' if "mesh" in body else ""
    path = _write(tmp_path, f"bodies = [{body}]\n{meshes}")
    with pytest.raises(WorldFileError) as err:
        load_world(path)
    assert str(path) in str(err.value) and field in str(err.value)
    assert words in str(err.value)


def test_json_world_and_syntax_error(tmp_path: Path) -> None:
    data = {"bodies": [{"shape": "plane", "position": [0, 0, 0]},
                       {"shape": "box", "half_extents": [1, 1, 1], "position": [0, 0, 1]}]}
    loaded = load_world(_write(tmp_path, json.dumps(data), "w.json"))
    assert loaded.world.count == 2
    with pytest.raises(WorldFileError, match=r"bad\.toml: not valid TOML: "):
        load_world(_write(tmp_path, "bodies = [", "bad.toml"))
