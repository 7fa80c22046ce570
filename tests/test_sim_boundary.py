"""World files: rolling resistance per material and the world boundary (issue #16)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.sim import World, WorldFileError, load_default_world, load_world
from dve.sim.physics import shapes
from dve.sim.physics.boundary import MIN_MARGIN, Boundary, default_boundary

MATERIALS = """
[materials.rubber]
rolling_resistance = 0.03
[materials.plain]
friction = 0.4
"""


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "w.toml"
    path.write_text(text)
    return path


def test_rolling_resistance_comes_from_the_material_the_body_or_the_default(tmp_path) -> None:
    loaded = load_world(_write(tmp_path, """bodies = [
  { name = "a", shape = "sphere", radius = 0.2, position = [0, 0, 1], material = "rubber" },
  { name = "b", shape = "sphere", radius = 0.2, position = [1, 0, 1], rolling_resistance = 0.1 },
  { name = "c", shape = "sphere", radius = 0.2, position = [2, 0, 1], material = "plain" },
  { name = "d", shape = "sphere", radius = 0.2, position = [3, 0, 1] },
]""" + MATERIALS))
    w = loaded.world
    got = [float(w.rolling_resistance[w.row(loaded.bodies[n])]) for n in "abcd"]
    assert got == [0.03, 0.1, 0.01, 0.01]


@pytest.mark.parametrize(("value", "words"), [(-0.1, "must not be negative"),
                                              (1.5, "must be at most 1"),
                                              ('"high"', "expected a number")])
def test_bad_rolling_resistance_names_the_field(tmp_path, value, words) -> None:
    path = _write(tmp_path, f"[materials.m]\nrolling_resistance = {value}\n")
    with pytest.raises(WorldFileError, match=words) as err:
        load_world(path)
    assert "materials.m.rolling_resistance" in str(err.value)


def test_the_file_gives_the_boundary(tmp_path) -> None:
    loaded = load_world(_write(tmp_path, """
bodies = [{ shape = "box", half_extents = [1, 1, 1], position = [0, 0, 1] }]
[boundary]
min = [-5, -6, -1]
max = [5, 6, 7]
"""))
    assert loaded.boundary.min.tolist() == [-5, -6, -1]
    assert loaded.boundary.max.tolist() == [5, 6, 7]


@pytest.mark.parametrize(("boundary", "field", "words"), [
    ("min = [0, 0, 0]\nmax = [1, 1, 0]", "boundary.max", "greater than min"),
    ("min = [0, 0, 0]", "boundary.max", "missing"),
    ("min = [-1, -1, -1]\nmax = [1, 1, 1]", "bodies[1].position", "outside the boundary"),
])
def test_bad_boundaries_name_the_field(tmp_path, boundary, field, words) -> None:
    path = _write(tmp_path, f"""bodies = [
  {{ shape = "sphere", radius = 0.2, position = [0, 0, 0.5] }},
  {{ shape = "sphere", radius = 0.2, position = [3, 0, 0.5] }},
]
[boundary]
{boundary}
""")
    with pytest.raises(WorldFileError, match=words) as err:
        load_world(path)
    assert field in str(err.value)


def test_the_default_world_boundary_encloses_rooms_and_bodies_with_a_margin() -> None:
    loaded = load_default_world()
    b = loaded.boundary
    for room in loaded.rooms:
        assert np.all(room.min - b.min >= MIN_MARGIN) and np.all(b.max - room.max >= MIN_MARGIN)
    assert b.holds(loaded.world.position)
    assert b.min.tolist() == [-50.0, -50.0, -30.0] and b.max.tolist() == [70.0, 38.2, 40.0]


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-1e3, 1e3), st.floats(-1e3, 1e3), st.floats(-1e3, 1e3),
                          st.floats(0.01, 5.0)), min_size=1, max_size=8))
def test_the_derived_boundary_holds_every_body_with_room_to_spare(bodies) -> None:
    w = World()
    for x, y, z, radius in bodies:
        w.add_body(shapes.sphere(radius), (x, y, z))
    b = default_boundary(w)
    assert np.all(w.position - w.shape_dims[:, :1] - b.min >= MIN_MARGIN - 1e-9)
    assert np.all(b.max - w.position - w.shape_dims[:, :1] >= MIN_MARGIN - 1e-9)


def test_outside_is_per_row_and_catches_non_finite_positions() -> None:
    b = Boundary(np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
    p = np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0], [0.0, 1.5, 0.0], [np.nan, 0.0, 0.0]])
    assert b.outside(p).tolist() == [False, False, True, True]
    assert b.holds(p[:2]) and not b.holds(p) and not b.holds(p[3:]) and b.holds(p[:0])
