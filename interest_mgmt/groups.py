"""Multicast group pools and the stable mapping from grid cells to groups.

A pool is a block of administratively scoped IPv4 multicast addresses (it must lie inside
239.255.0.0/16, RFC 2365's local scope) times a run of UDP ports; group index ``g`` is address
``base + g % n_addresses`` on port ``port + g // n_addresses``.

Cells map to groups in one of two documented, stable ways (no Python ``hash``, so every process
and every run agrees):

* ``"tiled"`` (default): the pool is laid out as an ``a × b`` (2D) or ``a × b × c`` (3D) tile and
  cell ``(i, j[, k])`` takes group ``(i mod a) + a·(j mod b) [+ a·b·(k mod c)]``. Any window of
  ``a × b`` neighbouring cells has distinct groups, so a 5×5 neighbourhood never shares a group
  when ``a, b ≥ 5``; cells one tile apart share a group (the pool is reused like a wallpaper).
* ``"hashed"``: ``splitmix64(packed cell key) mod pool size``; spreads load evenly but neighbours
  may collide.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from dve.interest_mgmt.errors import GroupPoolError

SCOPE = ipaddress.IPv4Network("239.255.0.0/16")
Mapping = Literal["tiled", "hashed"]


def _tile_shape(size: int, dims: int) -> tuple[int, ...]:
    """Factor the pool into ``dims`` near-equal factors (largest divisors first)."""
    shape: list[int] = []
    rest = size
    for left in range(dims, 1, -1):
        target = round(rest ** (1.0 / left))
        a = max(d for d in range(1, target + 1) if rest % d == 0)
        shape.append(a)
        rest //= a
    shape.append(rest)
    return tuple(shape)


def splitmix64(x: np.ndarray) -> np.ndarray:
    """The splitmix64 finalizer: a fixed, well-mixing bijection on 64-bit integers."""
    z = x.astype(np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


@dataclass(frozen=True)
class GroupPool:
    """A block of multicast groups: ``network`` (CIDR inside 239.255.0.0/16) × ``n_ports``."""

    network: str = "239.255.1.0/24"
    port: int = 3000
    n_ports: int = 1
    mapping: Mapping = "tiled"
    _net: ipaddress.IPv4Network = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            net = ipaddress.IPv4Network(self.network)
        except ValueError as exc:
            raise GroupPoolError(f"network {self.network!r}: {exc}") from exc
        if not net.subnet_of(SCOPE):
            raise GroupPoolError(f"network {self.network!r} is not inside {SCOPE}")
        if not (self.port >= 1 and self.port + self.n_ports - 1 <= 65535 and self.n_ports >= 1):
            raise GroupPoolError(f"ports {self.port}..{self.port + self.n_ports - 1} invalid")
        if self.mapping not in ("tiled", "hashed"):
            raise GroupPoolError(f"mapping must be 'tiled' or 'hashed', got {self.mapping!r}")
        object.__setattr__(self, "_net", net)

    @property
    def n_addresses(self) -> int:
        return self._net.num_addresses

    @property
    def size(self) -> int:
        return self.n_addresses * self.n_ports

    def group_of_cells(self, cells: np.ndarray) -> np.ndarray:
        """Group index of integer cell coordinates ``(..., dims)``."""
        cells = np.asarray(cells, np.int64)
        if self.mapping == "hashed":
            packed = np.zeros(cells.shape[:-1], np.uint64)
            for axis in range(cells.shape[-1]):
                packed = packed * np.uint64(0x100000001B3) + cells[..., axis].astype(np.uint64)
            return (splitmix64(packed) % np.uint64(self.size)).astype(np.int64)
        shape = _tile_shape(self.size, cells.shape[-1])
        group = np.zeros(cells.shape[:-1], np.int64)
        stride = 1
        for axis, extent in enumerate(shape):
            group += np.mod(cells[..., axis], extent) * stride
            stride *= extent
        return group

    def endpoint(self, group: int) -> tuple[str, int]:
        """(multicast address, UDP port) of one group index."""
        if not 0 <= group < self.size:
            raise GroupPoolError(f"group {group} outside pool of {self.size}")
        address = self._net.network_address + group % self.n_addresses
        return str(address), self.port + group // self.n_addresses

    def endpoints(self, groups: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Vectorized :meth:`endpoint`: IPv4 addresses as uint32 and ports."""
        groups = np.asarray(groups, np.int64)
        base = int(self._net.network_address)
        return ((base + groups % self.n_addresses).astype(np.uint32),
                (self.port + groups // self.n_addresses).astype(np.int64))
