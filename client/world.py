"""The client's copy of the world description, matched to the server's by its hash.

The Welcome carries the SHA-256 of the server's world file. The client needs the file's
building (rooms and portals) to know which room groups to join; it uses the file it was
given, or the world shipped in the package, when the hash matches, and otherwise goes on
with grid groups only (and says so).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from dve.interest_mgmt.building import Building, building_from_world
from dve.sim.errors import SimError
from dve.sim.physics.worldfile import LoadedWorld, load_default_world, load_world


@dataclass(frozen=True)
class LocalWorld:
    """The matched world (or None) and a line saying how the match went."""

    loaded: LoadedWorld | None
    building: Building | None
    note: str


def file_hash(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def match_world(world_hash: str, path: str | None = None) -> LocalWorld:
    """Load ``path`` (or the packaged default world) if its hash is ``world_hash``."""
    try:
        if path is not None:
            if file_hash(path) != world_hash:
                return LocalWorld(None, None, f"{path} is not the server's world (hash differs)")
            loaded = load_world(path)
        else:
            loaded = load_default_world()
            if file_hash(loaded.source) != world_hash:
                return LocalWorld(None, None, "server runs a world this client was not given")
    except (OSError, SimError) as exc:
        return LocalWorld(None, None, f"cannot load the world: {exc}")
    building = building_from_world(loaded) if loaded.rooms else None
    return LocalWorld(loaded, building, f"world {loaded.name} matches the server's")
