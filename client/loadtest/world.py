"""The world a spawned load-test server simulates: a ground plane and ``M - 1`` props.

The server only loads worlds from files (``dve server --world``), so the load test writes
one: props (spheres) scattered uniformly over a square field whose side grows with the
square root of the count (one prop per ``SPACING_M``², as in bench/bench_server.py), so
interest management sees the same density at any size. Props are static by default
(scenery the server still publishes by heartbeat); dynamic props rest on the ground and
fall asleep. The file is JSON (the world format allows it) because it parses faster than
TOML at 10,000 bodies.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

SPACING_M = 8.0
PROP_RADIUS = 0.3
PROP_KINDS = ("static", "dynamic")


class WorldSpecError(ValueError):
    """A load-test world that cannot be made (too few entities, unknown prop kind)."""


def field_side(entities: int) -> float:
    """Side of the square the props cover (metres)."""
    return SPACING_M * math.sqrt(max(entities, 1))


def world_document(entities: int, prop_kind: str = "static", seed: int = 6) -> dict:
    """The world file's content: ``entities`` bodies in all, the ground plane included."""
    if entities < 1:
        raise WorldSpecError(f"a world needs at least 1 entity (the ground), got {entities}")
    if prop_kind not in PROP_KINDS:
        raise WorldSpecError(f"prop kind {prop_kind!r}: use one of {', '.join(PROP_KINDS)}")
    rng = np.random.default_rng(seed)
    half = field_side(entities) / 2
    xy = rng.uniform(-half, half, (entities - 1, 2)).round(3)
    bodies = [{"name": "ground", "shape": "plane", "kind": "static", "position": [0, 0, 0]}]
    bodies += [{"shape": "sphere", "kind": prop_kind, "radius": PROP_RADIUS,
                "position": [x, y, PROP_RADIUS]} for x, y in xy.tolist()]
    return {"format": "dve-world/1", "name": f"loadtest-{entities}", "bodies": bodies}


def write_world(folder: Path, entities: int, prop_kind: str = "static", seed: int = 6) -> Path:
    """Write the world file into ``folder``; returns its path."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"loadtest-world-{entities}-{prop_kind}.json"
    path.write_text(json.dumps(world_document(entities, prop_kind, seed)))
    return path
