"""Exceptions of interest management; each names the input that is wrong."""

from __future__ import annotations


class InterestError(Exception):
    """Base class of every interest-management error."""


class GroupPoolError(InterestError):
    """A multicast group pool is outside 239.255.0.0/16 or otherwise unusable."""


class GridConfigError(InterestError):
    """A grid is configured with a non-positive cell size, bad dimension or radius."""


class GeometryError(InterestError):
    """Rooms, portals or walls do not describe a usable building (overlaps, bad portals)."""


class ShapeMismatchError(InterestError):
    """Struct-of-arrays inputs disagree in length or width."""
