"""Packed entity keys: ``site << 32 | application << 16 | entity`` in one int64.

Sorted int64 columns keyed this way let a client's tables, a session file's late-join
state and the replayer find thousands of entities with one ``searchsorted``; an owner
(site, application) packs the same way with entity 0.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from dve.protocol.records import EntityId


def entity_keys(ids: np.ndarray) -> np.ndarray:
    """Packed int64 keys of ``(N, 3)`` (site, application, entity) ids."""
    ids = np.asarray(ids, np.int64).reshape(-1, 3)
    return (ids[:, 0] << 32) | (ids[:, 1] << 16) | ids[:, 2]


def entity_key(entity: EntityId | Sequence[int]) -> int:
    """The packed key of one (site, application, entity) id."""
    site, application, number = entity
    return (int(site) << 32) | (int(application) << 16) | int(number)


def key_to_id(key: int) -> EntityId:
    """The entity id of a packed key."""
    return EntityId((key >> 32) & 0xFFFF, (key >> 16) & 0xFFFF, key & 0xFFFF)


def keys_to_ids(keys: np.ndarray) -> np.ndarray:
    """``(N, 3)`` int64 (site, application, entity) of packed keys, vectorised."""
    keys = np.asarray(keys, np.int64).reshape(-1)
    return np.stack([(keys >> 32) & 0xFFFF, (keys >> 16) & 0xFFFF, keys & 0xFFFF], axis=1)


def owner_keys(sites: np.ndarray, applications: np.ndarray) -> np.ndarray:
    """Packed keys of owners (site, application, entity 0), vectorised."""
    return (np.asarray(sites, np.int64) << 32) | (np.asarray(applications, np.int64) << 16)


def owner_rows(owners: dict[int, tuple[int, int]]) -> np.ndarray:
    """``(k, 5)`` int64 rows (site, application, entity, owner site, owner application) of
    an entity key -> owner map, sorted by key: the late-join snapshot's owner table."""
    if not owners:
        return np.zeros((0, 5), np.int64)
    keys = np.array(sorted(owners), np.int64)
    held = np.array([owners[k] for k in keys.tolist()], np.int64).reshape(-1, 2)
    return np.concatenate([keys_to_ids(keys), held], axis=1)
