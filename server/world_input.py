"""Bounds on what clients may put into the world (positions, velocities): refused before
anything is applied, so no client value can send a body where the physics cannot follow."""

from __future__ import annotations

#: Metres (or m/s) from the origin beyond which client input is refused, and the speed
#: past which a body is removed (positions: the world's boundary, ``LoadedWorld.boundary``).
WORLD_LIMIT = 1.0e5


class OutOfWorld(ValueError):
    """A client's value lies outside the world's bounds (``WORLD_LIMIT``)."""


def check_within(vector: tuple[float, ...], what: str) -> None:
    """Raise :class:`OutOfWorld` when a component of ``vector`` exceeds ``WORLD_LIMIT``."""
    if max(abs(x) for x in vector) > WORLD_LIMIT:
        raise OutOfWorld(f"{what} {tuple(vector)} beyond {WORLD_LIMIT} m")
