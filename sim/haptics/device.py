"""Haptic devices and surface materials: the numbers the force model is tuned against.

Device limits are CHAI3D's device specifications (maximum stable stiffness at a 1 kHz servo
rate and peak force); a stiffer material than the device can render would make it buzz, so
the renderer uses ``min(material.stiffness, device.max_stiffness)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dve.sim.errors import SimError


class HapticsError(SimError, ValueError):
    """A haptic device, material or tool was given impossible parameters."""


def _non_negative(owner: str, **values: float) -> None:
    for name, v in values.items():
        if not (math.isfinite(v) and v >= 0.0):
            raise HapticsError(f"{owner}: {name} must be a finite number >= 0, got {v!r}")


@dataclass(frozen=True)
class DeviceProfile:
    """What one haptic device can render."""

    name: str
    max_stiffness: float  # N/m, stable at servo_rate
    max_force: float  # N, peak
    servo_rate: float = 1000.0  # Hz

    def __post_init__(self) -> None:
        _non_negative(self.name, max_stiffness=self.max_stiffness, max_force=self.max_force)
        if not self.servo_rate > 0.0:
            raise HapticsError(f"{self.name}: servo_rate must be positive")


#: CHAI3D device tables (stiffness from its 1 kHz specs; peak forces from the same sources).
DEVICES: dict[str, DeviceProfile] = {
    p.name: p
    for p in (
        DeviceProfile("touch", max_stiffness=400.0, max_force=3.3),
        DeviceProfile("omni", max_stiffness=700.0, max_force=3.3),
        DeviceProfile("desktop", max_stiffness=1000.0, max_force=7.9),
        DeviceProfile("falcon", max_stiffness=3000.0, max_force=8.0),
        DeviceProfile("omega", max_stiffness=5000.0, max_force=12.0),
    )
}


@dataclass(frozen=True)
class Material:
    """Surface properties of seed §4.5.5: spring k, viscosity b, friction f_c and depth d.

    ``friction_depth`` is the seed's depth constant d (1/m): the friction term grows with
    how deep the tool sits below the contact point. ``max_friction_term`` keeps
    f_r = f_c·(1 + d·depth) below 1, as the seed requires.
    """

    stiffness: float = 1000.0  # N/m
    damping: float = 1.0  # N·s/m
    friction: float = 0.0  # f_c, dimensionless
    friction_depth: float = 0.0  # d, 1/m
    max_friction_term: float = 0.95

    def __post_init__(self) -> None:
        _non_negative("material", stiffness=self.stiffness, damping=self.damping,
                      friction=self.friction, friction_depth=self.friction_depth)
        if not 0.0 <= self.max_friction_term < 1.0:
            raise HapticsError("material: max_friction_term must lie in [0, 1)")

    def friction_term(self, depth: float) -> float:
        """Seed: f_r = f_c·(1 + ‖p_c − p_t‖·d), capped below 1."""
        return min(self.friction * (1.0 + depth * self.friction_depth), self.max_friction_term)
