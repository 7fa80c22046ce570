"""Haptic force model of seed §4.5: god-object proxy on signed distance fields, 1 kHz.

Each tool tip drags a proxy (the god object) that never enters an object: the proxy moves
toward the tip by sphere tracing along the segment (the potential is a lower bound of the
distance, so a step of ``phi`` cannot cross a surface), and stops at the first surface it
meets. While blocked, the proxy slides to the surface point nearest the tip by tangent-plane
projection plus a Newton step onto ``phi = 0`` from where it is, so it stays on the side it
came from: a tip pushed through a thin wall in one step is pulled back, not out the far side.

The proxy is the seed's virtual contact point p_c; friction resets it toward the previous one
by the restoring vector F_r = (p_c − p_c+Δt)·f_r and re-intersects the ray from the tip
through the reset point with the surface. The force is F = k·(p_c − p_t) − b·v_rel (the
seed's viscous term, signed to oppose the tip's motion relative to the surface), clamped to
the device's peak force.

Bodies carry a pose; the tip is transformed into the body frame, so a moving body's field
moves with it and a proxy in contact rides along. The servo loop handles one tool at a time
with plain floats: for one point numpy's per-call overhead costs more than the arithmetic.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from dve.sim import quat
from dve.sim.haptics.device import DeviceProfile, HapticsError, Material
from dve.sim.haptics.shapes import DistanceField
from dve.sim.physics.world import World

_NO_BODY = -1
Vec3 = tuple[float, float, float]


class HapticBody:
    """A touchable body: distance field in its own frame, a material and a pose."""

    def __init__(self, field: DistanceField, material: Material | None = None,
                 position: Sequence[float] = (0.0, 0.0, 0.0),
                 orientation: Sequence[float] = (0.0, 0.0, 0.0, 1.0)) -> None:
        self.field = field
        self.material = material or Material()
        self.set_pose(position, orientation)

    def set_pose(self, position: Sequence[float], orientation: Sequence[float],
                 linear_velocity: Sequence[float] = (0.0, 0.0, 0.0),
                 angular_velocity: Sequence[float] = (0.0, 0.0, 0.0)) -> None:
        """Place the body (quaternion x, y, z, w) and give its velocity for the damper."""
        q = quat.normalize(np.asarray(orientation, dtype=float).reshape(4))
        self.position = tuple(float(v) for v in position)
        self.orientation = tuple(q.tolist())
        self.rotation = tuple(quat.to_matrix(q).ravel().tolist())
        self.linear_velocity = tuple(float(v) for v in linear_velocity)
        self.angular_velocity = tuple(float(v) for v in angular_velocity)

    def to_local(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """World point into the body frame: R^T (p − c)."""
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = self.rotation
        cx, cy, cz = self.position
        dx, dy, dz = x - cx, y - cy, z - cz
        return (r0 * dx + r3 * dy + r6 * dz, r1 * dx + r4 * dy + r7 * dz,
                r2 * dx + r5 * dy + r8 * dz)

    def to_world(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """Body-frame point into the world: R p + c."""
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = self.rotation
        cx, cy, cz = self.position
        return (r0 * x + r1 * y + r2 * z + cx, r3 * x + r4 * y + r5 * z + cy,
                r6 * x + r7 * y + r8 * z + cz)

    def rotate_to_world(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """Body-frame vector into the world: R v."""
        r0, r1, r2, r3, r4, r5, r6, r7, r8 = self.rotation
        return (r0 * x + r1 * y + r2 * z, r3 * x + r4 * y + r5 * z, r6 * x + r7 * y + r8 * z)

    def surface_velocity(self, x: float, y: float, z: float) -> tuple[float, float, float]:
        """Velocity of the body's material at world point p: v + ω × (p − c)."""
        vx, vy, vz = self.linear_velocity
        wx, wy, wz = self.angular_velocity
        cx, cy, cz = self.position
        rx, ry, rz = x - cx, y - cy, z - cz
        return vx + wy * rz - wz * ry, vy + wz * rx - wx * rz, vz + wx * ry - wy * rx


def follow_world(bodies: Sequence[HapticBody], world: World, ids: Sequence[int]) -> None:
    """Copy pose and velocity of world entities ``ids`` onto the matching haptic bodies.

    Called once per physics frame (not per servo tick): between frames the haptic loop
    renders the last pose, as CHAI3D does with its slower simulation thread.
    """
    rows = world.rows(np.asarray(ids, dtype=np.int64))
    if len(bodies) != rows.shape[0]:
        raise HapticsError(f"{len(bodies)} haptic bodies but {rows.shape[0]} entity ids")
    position = world.position[rows].tolist()
    orientation = world.orientation[rows].tolist()
    linear = world.linear_velocity[rows].tolist()
    angular = world.angular_velocity[rows].tolist()
    for body, p, q, v, w in zip(bodies, position, orientation, linear, angular, strict=True):
        body.set_pose(p, q, v, w)


def _unit(gx: float, gy: float, gz: float) -> tuple[float, float, float]:
    n = math.sqrt(gx * gx + gy * gy + gz * gz)
    if n < 1e-12:
        return 0.0, 0.0, 1.0
    return gx / n, gy / n, gz / n


class HapticRenderer:
    """Proxies and forces for ``n_tools`` tool tips against a set of bodies.

    ``min_step`` is the smallest sphere-tracing step: walls thinner than it may be skipped,
    so keep it below the thinnest wall (and below a grid's voxel size). ``max_slide`` bounds
    how far the proxy may slide along a surface per iteration, keeping it local.
    """

    def __init__(self, bodies: Sequence[HapticBody], device: DeviceProfile, n_tools: int = 1,
                 min_step: float = 5e-4, max_slide: float = 0.01, slide_iterations: int = 1,
                 max_march_steps: int = 64) -> None:
        if n_tools < 1:
            raise HapticsError(f"need at least one tool, got {n_tools}")
        if not (min_step > 0.0 and max_slide > 0.0 and slide_iterations >= 1):
            raise HapticsError("min_step and max_slide must be positive, slide_iterations >= 1")
        self.bodies = list(bodies)
        self.device = device
        self.min_step = float(min_step)
        self.max_slide = float(max_slide)
        self.slide_iterations = int(slide_iterations)
        self.max_march_steps = int(max_march_steps)
        self.skin = 0.1 * self.min_step  # tolerance of "on the surface" for a proxy
        self._proxy = [(0.0, 0.0, 0.0)] * n_tools  # world frame while free, body frame in contact
        self._body = [_NO_BODY] * n_tools
        self._force = [(0.0, 0.0, 0.0)] * n_tools

    @property
    def n_tools(self) -> int:
        return len(self._proxy)

    def reset(self, tool_positions: np.ndarray) -> None:
        """Put every proxy on its tool tip, out of contact (tips must be in free space)."""
        tips = np.asarray(tool_positions, dtype=float).reshape(self.n_tools, 3)
        self._proxy = [tuple(p) for p in tips.tolist()]
        self._body = [_NO_BODY] * self.n_tools
        self._force = [(0.0, 0.0, 0.0)] * self.n_tools

    @property
    def proxies(self) -> np.ndarray:
        """World positions ``(T, 3)`` of the proxies (the virtual contact points)."""
        return np.array([p if j == _NO_BODY else self.bodies[j].to_world(*p)
                         for p, j in zip(self._proxy, self._body, strict=True)])

    @property
    def contact_body(self) -> np.ndarray:
        """Index of the body each tool touches, −1 where the tool is free."""
        return np.array(self._body, dtype=np.int64)

    @property
    def forces(self) -> np.ndarray:
        """Forces ``(T, 3)`` of the last step, newtons, to be sent to the device."""
        return np.array(self._force)

    def step(self, tool_positions: np.ndarray, tool_velocities: np.ndarray) -> np.ndarray:
        """One servo tick for every tool; returns the forces ``(T, 3)``."""
        tips = np.asarray(tool_positions, dtype=float).reshape(self.n_tools, 3).tolist()
        vels = np.asarray(tool_velocities, dtype=float).reshape(self.n_tools, 3).tolist()
        for i, (p, v) in enumerate(zip(tips, vels, strict=True)):
            self.step_tool(i, *p, *v)
        return self.forces

    def step_tool(self, i: int, px: float, py: float, pz: float,
                  vx: float = 0.0, vy: float = 0.0, vz: float = 0.0) -> tuple[float, float, float]:
        """One servo tick for tool ``i`` with plain floats (the lean single-tool path)."""
        j = self._body[i]
        previous = self._proxy[i]
        normal = None
        if j == _NO_BODY:
            start = previous
        else:
            body = self.bodies[j]
            lx, ly, lz = previous
            normal = _unit(*body.field.sample_one(lx, ly, lz)[1:])
            tx, ty, tz = body.to_local(px, py, pz)
            start = body.to_world(lx, ly, lz)
            if normal[0] * (tx - lx) + normal[1] * (ty - ly) + normal[2] * (tz - lz) > 0.0:
                j = _NO_BODY  # tip is on the free side: try to follow it
        if j == _NO_BODY:
            hit, j = self._march(start, (px, py, pz))
            if j == _NO_BODY:  # free: the proxy joins the tip (or gets as far as it could)
                return self._release(i, *hit)
            old_contact = previous if self._body[i] == j else None
            contact = self.bodies[j].to_local(*hit)
            normal = None
        else:
            old_contact = previous
            contact = previous
        return self._touch(i, j, contact, normal, old_contact, px, py, pz, vx, vy, vz)

    def _release(self, i: int, px: float, py: float, pz: float) -> tuple[float, float, float]:
        """Free proxy at p, no force; a proxy short of the tip goes on from there next tick."""
        self._proxy[i] = (px, py, pz)
        self._body[i] = _NO_BODY
        self._force[i] = (0.0, 0.0, 0.0)
        return self._force[i]

    def _scene_potential(self, x: float, y: float, z: float) -> tuple[float, int]:
        """Smallest potential over all bodies at a world point, and which body gives it."""
        best, which = math.inf, _NO_BODY
        for j, body in enumerate(self.bodies):
            lx, ly, lz = body.to_local(x, y, z)
            radius = body.field.bounding_radius
            if radius != math.inf and math.sqrt(lx * lx + ly * ly + lz * lz) - radius >= best:
                continue  # bounding sphere already farther than the best surface
            phi = body.field.potential_one(lx, ly, lz)
            if phi < best:
                best, which = phi, j
        return best, which

    def _march(self, a: tuple[float, float, float],
               b: tuple[float, float, float]) -> tuple[tuple[float, float, float], int]:
        """Farthest free point on segment a→b and the body blocking it (−1 if none).

        After ``max_march_steps`` the march stops where it got to, short of b: the proxy
        then lags the tip for a tick rather than jumping past a surface it has not seen.
        """
        ax, ay, az = a
        dx, dy, dz = b[0] - ax, b[1] - ay, b[2] - az
        length = math.sqrt(dx * dx + dy * dy + dz * dz)
        phi, j = self._scene_potential(ax, ay, az)
        if phi < -self.skin:
            return a, j  # a body moved over the proxy: push out from here
        phi = max(phi, 0.0)  # a proxy on the surface sits within round-off of phi = 0
        if phi >= length:
            return b, _NO_BODY  # the whole segment lies in the free ball around a
        ux, uy, uz = dx / length, dy / length, dz / length
        s = 0.0
        for _ in range(self.max_march_steps):
            s_next = min(s + max(phi, self.min_step), length)
            phi_next, j = self._scene_potential(ax + ux * s_next, ay + uy * s_next,
                                                az + uz * s_next)
            if phi_next < 0.0:
                s = s + (s_next - s) * phi / (phi - phi_next)  # secant onto phi = 0
                return (ax + ux * s, ay + uy * s, az + uz * s), j
            s, phi = s_next, phi_next
            if s >= length or phi >= length - s:
                return b, _NO_BODY
        return (ax + ux * s, ay + uy * s, az + uz * s), _NO_BODY

    def _slide(self, field: DistanceField, contact: tuple[float, float, float],
               normal: tuple[float, float, float] | None, tx: float, ty: float,
               tz: float) -> tuple[float, float, float]:
        """Move a surface point toward the surface point nearest the tip (body frame).

        Each iteration projects the tip onto the tangent plane at the contact, then takes a
        Newton step back onto phi = 0; the normal found there serves the next iteration.
        """
        cx, cy, cz = contact
        nx, ny, nz = normal or _unit(*field.sample_one(cx, cy, cz)[1:])
        for _ in range(self.slide_iterations):
            depth = nx * (tx - cx) + ny * (ty - cy) + nz * (tz - cz)
            mx, my, mz = tx - nx * depth - cx, ty - ny * depth - cy, tz - nz * depth - cz
            move = math.sqrt(mx * mx + my * my + mz * mz)
            if move > self.max_slide:
                scale = self.max_slide / move
                mx, my, mz = mx * scale, my * scale, mz * scale
            cx, cy, cz = cx + mx, cy + my, cz + mz
            phi, gx, gy, gz = field.sample_one(cx, cy, cz)
            nx, ny, nz = _unit(gx, gy, gz)
            cx, cy, cz = cx - phi * nx, cy - phi * ny, cz - phi * nz
        return cx, cy, cz

    def _touch(self, i: int, j: int, contact: Vec3, normal: Vec3 | None,
               old_contact: Vec3 | None, px: float, py: float, pz: float, vx: float, vy: float,
               vz: float) -> Vec3:
        """Contact with body j: slide, apply friction, compute and clamp the force."""
        body = self.bodies[j]
        material = body.material
        tx, ty, tz = body.to_local(px, py, pz)
        cx, cy, cz = self._slide(body.field, contact, normal, tx, ty, tz)
        if old_contact is not None and material.friction > 0.0:
            cx, cy, cz = self._apply_friction(body.field, material, (cx, cy, cz), old_contact,
                                              tx, ty, tz)
        k = min(material.stiffness, self.device.max_stiffness)
        fx, fy, fz = body.rotate_to_world(k * (cx - tx), k * (cy - ty), k * (cz - tz))
        wx, wy, wz = body.to_world(cx, cy, cz)
        sx, sy, sz = body.surface_velocity(wx, wy, wz)
        b = material.damping
        fx, fy, fz = fx - b * (vx - sx), fy - b * (vy - sy), fz - b * (vz - sz)
        magnitude = math.sqrt(fx * fx + fy * fy + fz * fz)
        limit = self.device.max_force
        if magnitude > limit:
            scale = limit / magnitude
            fx, fy, fz = fx * scale, fy * scale, fz * scale
        self._proxy[i] = (cx, cy, cz)
        self._body[i] = j
        self._force[i] = (fx, fy, fz)
        return self._force[i]

    @staticmethod
    def _apply_friction(field: DistanceField, material: Material,
                        new: tuple[float, float, float], old: tuple[float, float, float],
                        tx: float, ty: float, tz: float) -> tuple[float, float, float]:
        """Seed's restoring vector: p_n = p_c+Δt + f_r·(p_c − p_c+Δt), back onto the surface.

        The reset point is re-projected along the ray from the tip through it, as the seed
        prescribes; it lies within the friction lag of the surface, so one Newton step on
        phi along the ray lands on it.
        """
        nx, ny, nz = new
        depth = math.sqrt((nx - tx) ** 2 + (ny - ty) ** 2 + (nz - tz) ** 2)
        fr = material.friction_term(depth)
        rx, ry, rz = nx + fr * (old[0] - nx), ny + fr * (old[1] - ny), nz + fr * (old[2] - nz)
        dx, dy, dz = rx - tx, ry - ty, rz - tz
        s = math.sqrt(dx * dx + dy * dy + dz * dz)
        if s < 1e-12:
            return new
        ux, uy, uz = dx / s, dy / s, dz / s
        phi, gx, gy, gz = field.sample_one(rx, ry, rz)
        slope = gx * ux + gy * uy + gz * uz
        if slope > 1e-6:  # else the ray grazes the surface: keep the reset point
            s -= phi / slope
        return tx + ux * s, ty + uy * s, tz + uz * s
