"""A generated office floor for the interest benchmark and tests: many rooms, random doors."""

from __future__ import annotations

import numpy as np

from dve.interest_mgmt.building import Building, build_building


def grid_building(nx: int, ny: int, room: float = 10.0, wall: float = 0.2, height: float = 3.0,
                  door_width: float = 1.2, door_height: float = 2.2, door_fraction: float = 0.6,
                  seed: int = 0) -> Building:
    """A dense office floor: ``nx × ny`` rooms in a grid, doors at random spots in the walls.

    A random spanning tree of doors keeps every room reachable; each other neighbour pair gets
    a door with probability ``door_fraction``.
    """
    rng = np.random.default_rng(seed)
    pitch = room + wall
    ij = np.stack(np.meshgrid(np.arange(nx), np.arange(ny), indexing="ij"), -1).reshape(-1, 2)
    lo = np.column_stack([ij * pitch, np.zeros(len(ij))])
    hi = lo + np.array([room, room, height])
    names = [f"r{i}_{j}" for i, j in ij]
    pairs = [(i * ny + j, (i + 1) * ny + j, 0) for i in range(nx - 1) for j in range(ny)]
    pairs += [(i * ny + j, i * ny + j + 1, 1) for i in range(nx) for j in range(ny - 1)]
    order = rng.permutation(len(pairs))
    parent = list(range(nx * ny))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    portals = []
    for k in order:
        a, b, axis = pairs[k]
        joined = find(a) != find(b)
        if joined:
            parent[find(a)] = find(b)
        if joined or rng.random() < door_fraction:
            center = np.zeros(3)
            center[axis] = hi[a, axis] + wall / 2
            other = 1 - axis
            margin = door_width / 2 + 0.3
            center[other] = rng.uniform(lo[a, other] + margin, hi[a, other] - margin)
            center[2] = door_height / 2
            normal = np.eye(3)[axis]
            portals.append((f"d{k}", names[a], names[b], center, normal, door_width, door_height))
    return build_building(names, lo, hi, portals)
