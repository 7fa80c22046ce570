"""Exception types of the simulation core.

Every error the library raises on purpose derives from :class:`SimError`, so callers
(the server, the CLI) can catch the whole family while tests can ask for the exact kind.
"""

from __future__ import annotations


class SimError(Exception):
    """Base class of all errors raised by ``dve.sim``."""


class ShapeError(SimError, ValueError):
    """A shape was given impossible dimensions (zero radius, negative extent, ...)."""


class BodyError(SimError, ValueError):
    """A body was given an impossible property (negative mass, dynamic plane, ...)."""


class UnknownBodyError(SimError, KeyError):
    """An entity id that is not (or no longer) in the world."""


class MeshError(SimError, ValueError):
    """A mesh file could not be read or holds no triangles."""


class BackendError(SimError, RuntimeError):
    """A compute backend was requested that cannot run here."""


class WorldFileError(SimError, ValueError):
    """A world file is malformed; the message names the file and the offending field
    (``field`` is empty where the whole file is at fault: unreadable, not TOML/JSON)."""

    def __init__(self, path: str, field: str, problem: str) -> None:
        self.path = path
        self.field = field
        self.problem = problem
        super().__init__(f"{path}: {field}: {problem}" if field else f"{path}: {problem}")
