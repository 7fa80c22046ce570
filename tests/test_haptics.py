"""Haptic force model: walls, thin walls, friction, clamping, moving bodies, device data."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.sim import quat
from dve.sim.errors import ShapeError
from dve.sim.haptics.device import DEVICES, DeviceProfile, HapticsError, Material
from dve.sim.haptics.rendering import HapticBody, HapticRenderer, follow_world
from dve.sim.haptics.sdf import build_signed_distance_grid
from dve.sim.haptics.shapes import BoxField, PlaneField, SphereField, field_for_shape
from dve.sim.physics import shapes
from dve.sim.physics.mesh import TriangleMesh
from dve.sim.physics.world import World

STIFF = DeviceProfile("test", max_stiffness=1e6, max_force=1e6)
SPRING = Material(stiffness=500.0, damping=0.0)
ZERO = np.zeros((1, 3))


def _wall_fields() -> dict[str, object]:
    """A 1 cm wall (x in [-5, 5] mm) as an analytic box and as a voxelized trimesh box."""
    mesh = trimesh.creation.box((0.01, 0.2, 0.2))
    return {"box": BoxField((0.005, 0.1, 0.1)),
            "grid": build_signed_distance_grid(mesh, 0.002)}


WALLS = _wall_fields()


def _renderer(field: object, material: Material = SPRING, device: DeviceProfile = STIFF,
              start: tuple[float, float, float] = (0.02, 0.0, 0.0), **kw: float) -> HapticRenderer:
    r = HapticRenderer([HapticBody(field, material)], device, **kw)  # type: ignore[arg-type]
    r.reset(np.array([start]))
    return r


@pytest.mark.parametrize("kind", ["box", "grid"])
def test_force_along_wall_normal_proportional_to_depth(kind: str) -> None:
    forces = []
    depths = [0.0005, 0.001, 0.002, 0.003]
    for d in depths:
        r = _renderer(WALLS[kind])
        r.step(np.array([[0.0051, 0.01, 0.0]]), ZERO)  # just outside the +x face
        forces.append(r.step(np.array([[0.005 - d, 0.01, 0.0]]), ZERO)[0])
    forces = np.array(forces)
    np.testing.assert_allclose(forces[:, 1:], 0.0, atol=1e-6 * np.abs(forces[:, 0]).max())
    np.testing.assert_allclose(forces[:, 0], SPRING.stiffness * np.array(depths), rtol=0.02)


def test_free_tool_feels_nothing_and_proxy_follows() -> None:
    r = _renderer(WALLS["box"])
    f = r.step(np.array([[0.03, 0.02, -0.01]]), np.array([[1.0, 0.0, 0.0]]))
    assert np.all(f == 0.0)
    np.testing.assert_array_equal(r.proxies, [[0.03, 0.02, -0.01]])
    assert r.contact_body[0] == -1


@pytest.mark.parametrize("kind", ["box", "grid"])
def test_no_pass_through_a_1cm_wall_on_a_5cm_step(kind: str) -> None:
    r = _renderer(WALLS[kind], start=(0.02, 0.0, 0.0))
    f = r.step(np.array([[-0.03, 0.0, 0.0]]), ZERO)[0]  # 5 cm in one tick, ends behind
    assert r.proxies[0, 0] == pytest.approx(0.005, abs=1e-4)  # held on the entry face
    assert f[0] == pytest.approx(SPRING.stiffness * 0.035, rel=0.02)  # pulls back to +x
    for x in (-0.031, -0.029, -0.02):  # staying behind the wall keeps the contact
        f = r.step(np.array([[x, 0.001, 0.0]]), ZERO)[0]
        assert f[0] > 0.0 and r.contact_body[0] == 0
    f = r.step(np.array([[0.02, 0.0, 0.0]]), ZERO)[0]  # back out in front: released
    assert np.all(f == 0.0) and r.contact_body[0] == -1


def test_a_march_cut_short_never_jumps_the_proxy_past_the_wall() -> None:
    r = _renderer(WALLS["box"], start=(0.02, 0.0, 0.0), max_march_steps=1)
    tip = np.array([[-0.03, 0.0, 0.0]])
    assert np.all(r.step(tip, ZERO) == 0.0)  # got only to the entry face this tick
    assert r.proxies[0, 0] == pytest.approx(0.005, abs=1e-9)
    f = r.step(tip, ZERO)[0]
    assert f[0] > 0.0 and r.proxies[0, 0] == pytest.approx(0.005, abs=1e-4)


def test_naive_gradient_force_would_push_out_of_the_far_side() -> None:
    # Why the proxy matters: behind the wall the potential is positive (no contact there).
    field = WALLS["grid"]
    phi, grad = field.sample(np.array([[-0.004, 0.0, 0.0]]))
    assert phi[0] < 0.0 and grad[0, 0] < 0.0  # nearest face is the far one


def _slide(material: Material, depth: float, steps: int = 30) -> np.ndarray:
    r = _renderer(PlaneField(), material, start=(0.0, 0.0, 0.01))
    r.step(np.array([[0.0, 0.0, -depth]]), ZERO)
    forces = []
    for k in range(1, steps + 1):  # 1 mm per tick along +x at constant depth
        forces.append(r.step(np.array([[0.001 * k, 0.0, -depth]]),
                             np.array([[1.0, 0.0, 0.0]]))[0])
    return np.array(forces)


def test_friction_resists_sliding() -> None:
    smooth = _slide(Material(stiffness=500.0, damping=0.0, friction=0.0), 0.002)
    rough = _slide(Material(stiffness=500.0, damping=0.0, friction=0.4), 0.002)
    np.testing.assert_allclose(smooth[:, 0], 0.0, atol=1e-9)
    assert np.all(rough[5:, 0] < -0.05)  # opposes the +x motion
    np.testing.assert_allclose(rough[:, 2], 500.0 * 0.002, rtol=0.05)  # normal force kept


def test_friction_grows_with_depth() -> None:
    material = Material(stiffness=500.0, damping=0.0, friction=0.3, friction_depth=200.0)
    shallow = _slide(material, 0.001)[-1, 0]
    deep = _slide(material, 0.003)[-1, 0]
    assert deep < shallow < 0.0


def test_seed_friction_term_stays_below_one() -> None:
    m = Material(friction=0.5, friction_depth=10.0)
    assert m.friction_term(0.01) == pytest.approx(0.55)
    assert m.friction_term(100.0) == m.max_friction_term < 1.0


def test_damping_opposes_velocity_into_the_surface() -> None:
    r = _renderer(PlaneField(), Material(stiffness=500.0, damping=2.0), start=(0, 0, 0.01))
    f = r.step(np.array([[0.0, 0.0, -0.001]]), np.array([[0.0, 0.0, -0.1]]))[0]
    assert f[2] == pytest.approx(500.0 * 0.001 + 2.0 * 0.1)


def test_force_is_clamped_to_the_device_maximum() -> None:
    device = DEVICES["touch"]
    r = _renderer(PlaneField(), Material(stiffness=5000.0, damping=0.0), device,
                  start=(0.0, 0.0, 0.01))
    f = r.step(np.array([[0.0, 0.0, -0.05]]), ZERO)[0]
    assert np.linalg.norm(f) == pytest.approx(device.max_force)
    assert f[2] > 0.0 and abs(f[0]) < 1e-12
    r.reset(np.array([[0.0, 0.0, 0.01]]))
    f = r.step(np.array([[0.0, 0.0, -0.001]]), ZERO)[0]  # stiffness capped at the device's
    assert f[2] == pytest.approx(device.max_stiffness * 0.001)


def test_device_profiles_carry_chai3d_numbers() -> None:
    assert {n: (d.max_stiffness, d.max_force) for n, d in DEVICES.items()} == {
        "touch": (400.0, 3.3), "omni": (700.0, 3.3), "desktop": (1000.0, 7.9),
        "falcon": (3000.0, 8.0), "omega": (5000.0, 12.0)}
    assert all(d.servo_rate == 1000.0 for d in DEVICES.values())


def test_rotated_and_translated_body_pushes_along_its_own_normal() -> None:
    # Box rotated 90 degrees about z: its local +x face now faces world +y.
    q = quat.from_axis_angle(np.array([0.0, 0.0, 1.0]), math.pi / 2)
    body = HapticBody(BoxField((0.005, 0.1, 0.1)), SPRING, position=(1.0, 2.0, 0.0),
                      orientation=q)
    r = HapticRenderer([body], STIFF)
    r.reset(np.array([[1.0, 2.02, 0.0]]))
    f = r.step(np.array([[1.0, 2.003, 0.0]]), ZERO)[0]
    np.testing.assert_allclose(f, [0.0, 500.0 * 0.002, 0.0], atol=1e-9)


def test_proxy_rides_with_a_moving_body() -> None:
    body = HapticBody(PlaneField(), SPRING)
    r = HapticRenderer([body], STIFF)
    r.reset(np.array([[0.0, 0.0, 0.01]]))
    r.step(np.array([[0.0, 0.0, -0.002]]), ZERO)
    body.set_pose((0.05, 0.0, 0.001), quat.IDENTITY)  # plane slides 5 cm and rises 1 mm
    f = r.step(np.array([[0.0, 0.0, -0.002]]), ZERO)[0]
    assert f[2] == pytest.approx(500.0 * 0.003)
    assert r.proxies[0, 2] == pytest.approx(0.001)


def test_body_moving_onto_a_resting_tool_pushes_it_out() -> None:
    body = HapticBody(SphereField(0.05), SPRING, position=(0.1, 0.0, 0.0))
    r = HapticRenderer([body], STIFF)
    r.reset(np.array([[0.0, 0.0, 0.0]]))
    assert np.all(r.step(ZERO, ZERO) == 0.0)
    body.set_pose((0.048, 0.0, 0.0), quat.IDENTITY, linear_velocity=(-1.0, 0.0, 0.0))
    f = r.step(ZERO, ZERO)[0]
    assert f[0] < 0.0 and f[0] == pytest.approx(-500.0 * 0.002, rel=0.02)


def test_haptic_body_follows_a_world_entity() -> None:
    world = World()
    world.add_body(shapes.sphere(1.0), (5.0, 0.0, 0.0))  # another entity, not touched
    box_id = world.add_body(shapes.box((0.05, 0.05, 0.05)), (0.0, 0.0, 0.0))
    damped = Material(stiffness=500.0, damping=2.0)
    body = HapticBody(field_for_shape(shapes.box((0.05, 0.05, 0.05))), damped)
    row = world.row(box_id)
    world.position[row] = (0.2, 0.0, 0.0)
    world.orientation[row] = quat.from_axis_angle(np.array([0.0, 1.0, 0.0]), math.pi / 2)
    world.linear_velocity[row] = (0.0, 0.0, 0.3)
    follow_world([body], world, [box_id])
    assert body.position == (0.2, 0.0, 0.0) and body.linear_velocity == (0.0, 0.0, 0.3)
    r = HapticRenderer([body], STIFF)
    r.reset(np.array([[0.2, 0.0, 0.08]]))
    f = r.step(np.array([[0.2, 0.0, 0.049]]), ZERO)[0]
    # spring 500 N/m * 1 mm plus damping of the surface moving up into the tool at 0.3 m/s
    np.testing.assert_allclose(f, [0.0, 0.0, 0.5 + 2.0 * 0.3], atol=1e-9)
    with pytest.raises(HapticsError):
        follow_world([body, body], world, [box_id])


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1), st.floats(0.0005, 0.004))
def test_force_is_the_body_frame_force_rotated(q: list[float], depth: float) -> None:
    q = quat.normalize(np.array(q))
    body = HapticBody(BoxField((0.05, 0.05, 0.05)), SPRING, position=(0.3, -0.2, 0.1),
                      orientation=q)
    r = HapticRenderer([body], STIFF)
    local_start, local_tip = np.array([0.01, 0.0, 0.07]), np.array([0.01, 0.0, 0.05 - depth])
    to_world = quat.to_matrix(q)
    r.reset((to_world @ local_start + body.position)[None])
    f = r.step((to_world @ local_tip + body.position)[None], ZERO)[0]
    np.testing.assert_allclose(f, to_world @ [0.0, 0.0, 500.0 * depth], atol=1e-9)


def test_sphere_contact_normal_is_radial() -> None:
    r = _renderer(SphereField(0.05), start=(0.0, 0.0, 0.07))
    r.step(np.array([[0.0, 0.0, 0.051]]), ZERO)
    tip = np.array([0.01, 0.0, 0.045])
    for _ in range(4):  # the proxy slides a little further each tick on a curved surface
        f = r.step(tip[None], ZERO)[0]
    proxy = r.proxies[0]
    assert np.linalg.norm(proxy) == pytest.approx(0.05, abs=1e-6)
    np.testing.assert_allclose(f / np.linalg.norm(f), tip / np.linalg.norm(tip), atol=1e-3)


def test_tools_are_independent() -> None:
    r = HapticRenderer([HapticBody(PlaneField(), SPRING)], STIFF, n_tools=5)
    r.reset(np.column_stack((np.arange(5) * 0.01, np.zeros(5), np.full(5, 0.01))))
    depths = np.array([0.0, 0.001, 0.002, 0.003, 0.004])
    f = r.step(np.column_stack((np.arange(5) * 0.01, np.zeros(5), 0.0005 - depths)),
               np.zeros((5, 3)))
    np.testing.assert_allclose(f[:, 2], 500.0 * np.maximum(depths - 0.0005, 0.0), atol=1e-9)
    assert list(r.contact_body) == [-1, 0, 0, 0, 0]


def test_nearest_of_several_bodies_is_touched() -> None:
    bodies = [HapticBody(SphereField(0.02), SPRING, position=(0.0, 0.0, 0.0)),
              HapticBody(SphereField(0.02), SPRING, position=(0.1, 0.0, 0.0))]
    r = HapticRenderer(bodies, STIFF)
    r.reset(np.array([[0.1, 0.0, 0.05]]))
    r.step(np.array([[0.1, 0.0, 0.019]]), ZERO)
    assert r.contact_body[0] == 1


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3))
def test_analytic_fields_scalar_equals_batch(point: list[float]) -> None:
    for field in (SphereField(0.07), BoxField((0.05, 0.03, 0.08)), PlaneField()):
        phi, grad = field.sample(np.array([point]))
        np.testing.assert_allclose(field.sample_one(*point), [phi[0], *grad[0]], atol=1e-12)
        assert field.potential_one(*point) == pytest.approx(phi[0], abs=1e-12)


def test_box_field_matches_a_voxelized_box_mesh() -> None:
    grid = build_signed_distance_grid(trimesh.creation.box((0.2, 0.1, 0.06)), 0.01)
    box = BoxField((0.1, 0.05, 0.03))
    points = np.random.default_rng(5).uniform(grid.origin, grid.upper, (500, 3))
    np.testing.assert_allclose(grid.sample(points)[0], box.sample(points)[0], atol=0.01)


def test_field_for_sim_shapes() -> None:
    assert isinstance(field_for_shape(shapes.sphere(0.1)), SphereField)
    assert isinstance(field_for_shape(shapes.box((0.1, 0.2, 0.3))), BoxField)
    assert isinstance(field_for_shape(shapes.plane()), PlaneField)
    cube = trimesh.creation.box((1.0, 1.0, 1.0))
    mesh = shapes.mesh(TriangleMesh(np.asarray(cube.vertices), np.asarray(cube.faces)))
    assert field_for_shape(mesh, grid_spacing=0.1).potential_one(0.0, 0.0, 0.0) < 0.0
    with pytest.raises(ShapeError):
        field_for_shape(mesh)
    with pytest.raises(ShapeError):
        field_for_shape(shapes.capsule(0.1, 0.2))


@pytest.mark.parametrize("bad", [
    lambda: Material(stiffness=-1.0), lambda: Material(friction=math.nan),
    lambda: Material(max_friction_term=1.0), lambda: DeviceProfile("x", -1.0, 1.0),
    lambda: DeviceProfile("x", 1.0, 1.0, servo_rate=0.0),
    lambda: HapticRenderer([], STIFF, n_tools=0), lambda: HapticRenderer([], STIFF, min_step=0),
])
def test_impossible_parameters_raise(bad: object) -> None:
    with pytest.raises(HapticsError):
        bad()  # type: ignore[operator]


def test_impossible_shapes_raise() -> None:
    with pytest.raises(ShapeError):
        SphereField(0.0)
    with pytest.raises(ShapeError):
        BoxField((0.1, -0.1, 0.1))
