"""The shared row table (dve.sim.table): random adds and removes keep every column group
aligned with the id <-> row maps, exactly as a naive list model of the swap-remove says."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dve.sim import World
from dve.sim.dead_reckoning.publisher import DeadReckoningPublisher
from dve.sim.physics import shapes
from dve.sim.table import ROWS, RowTable, TableError

GROUPS = {
    "a": {"x": (np.float64, (), -1.0), "flag": (bool, (), True)},
    "b": {"v": (np.int32, (3,), 7), "name": ("S4", (), b""),
          "m": (np.float64, (2, ROWS), 0.5)},  # rows on the second axis
}


def _model_remove(model: list[int], rows: list[int]) -> None:
    """The swap-remove on a list: the survivors past the new end fill the holes, in order."""
    doomed = set(rows)
    end = len(model) - len(doomed)
    survivors = [model[i] for i in range(end, len(model)) if i not in doomed]
    for hole, moved in zip(sorted(r for r in doomed if r < end), survivors, strict=True):
        model[hole] = moved
    del model[end:]


def _write(table: RowTable, rows: np.ndarray) -> None:
    """Give the new rows values derived from their ids, so any misalignment shows."""
    ids = table.ids[rows]
    table.group("a").storage["x"][rows] = ids * 1.5
    table.group("a").storage["flag"][rows] = ids % 2 == 0
    table.group("b").storage["v"][rows] = ids[:, None] * [1, 2, 3]
    table.group("b").storage["name"][rows] = [str(i).encode() for i in ids]
    table.group("b").storage["m"][:, rows] = [ids, -ids]


def _check(table: RowTable, model: list[int], gone: set[int]) -> None:
    ids = np.array(model, np.int64)
    assert table.count == len(model) == len(table)
    np.testing.assert_array_equal(table.ids, ids)
    np.testing.assert_array_equal(table.find(ids), np.arange(len(model)))
    a, b = table.group("a"), table.group("b")
    np.testing.assert_array_equal(a["x"], ids * 1.5)
    np.testing.assert_array_equal(a["flag"], ids % 2 == 0)
    np.testing.assert_array_equal(b["v"], ids[:, None] * [1, 2, 3])
    assert b["name"].tolist() == [str(i).encode() for i in model]
    np.testing.assert_array_equal(b["m"], [ids, -ids])
    dead = np.array(sorted(gone), np.int64)
    assert not table.alive(dead).any()
    assert all(i in table for i in model) and not any(i in table for i in gone)


operation = st.one_of(
    st.tuples(st.just("add"), st.integers(0, 5)),
    st.tuples(st.just("add_ids"), st.integers(1, 4)),
    st.tuples(st.just("remove"), st.lists(st.floats(0, 1, exclude_max=True), max_size=6)),
)


@settings(max_examples=150, deadline=None)
@given(capacity=st.integers(1, 4), ops=st.lists(operation, max_size=25))
def test_random_adds_and_removes_match_a_list_model(capacity: int, ops: list) -> None:
    table = RowTable(capacity)
    for name, columns in GROUPS.items():
        table.register(name, columns)
    model: list[int] = []
    gone: set[int] = set()
    for op, arg in ops:
        if op == "add":
            first = table.next_id
            rows = table.add(arg)
            model += list(range(first, first + arg))
        elif op == "add_ids":  # explicit ids, above every id used so far, never reused
            ids = list(range(table.next_id + 3, table.next_id + 3 + arg))
            rows = table.add(arg, ids)
            model += ids
        else:
            rows = sorted({int(f * len(model)) for f in arg}) if model else []
            gone |= {model[r] for r in rows}
            table.remove(rows)
            _model_remove(model, rows)
            rows = np.zeros(0, np.int64)
        np.testing.assert_array_equal(rows, np.arange(len(model) - len(rows), len(model)))
        _write(table, rows)
        _check(table, model, gone)
        assert table.capacity >= max(table.count, capacity)


def test_new_rows_and_late_groups_get_the_fill_values() -> None:
    table = RowTable(2)
    a = table.register("a", GROUPS["a"])
    table.add(3)
    a["x"] = 5.0
    table.remove([0, 1, 2])
    table.add(1)  # a reused storage row starts from the fill again
    b = table.register("b", GROUPS["b"])  # a group registered late fills the rows there
    assert a["x"].tolist() == [-1.0] and a["flag"].tolist() == [True]
    assert b["v"].tolist() == [[7, 7, 7]] and b["name"].tolist() == [b""]
    assert b["m"].tolist() == [[0.5], [0.5]]


def test_misuse_is_refused() -> None:
    table = RowTable()
    table.register("a", GROUPS["a"])
    with pytest.raises(TableError):
        table.register("a", GROUPS["b"])
    table.add(2)
    with pytest.raises(TableError):
        table.add(1, [1])  # in use
    with pytest.raises(TableError):
        table.add(2, [5, 5])
    with pytest.raises(TableError):
        table.remove([2])
    assert table.count == 2 and table.find([0, 1, 2, -1]).tolist() == [0, 1, -1, -1]


def test_a_publisher_on_the_world_table_follows_its_removes() -> None:
    """The world removes, and the publisher's rows move with the bodies: one swap-remove."""
    world = World(capacity=2)
    ids = [world.add_body(shapes.sphere(0.1), (float(i), 0.0, 0.0)) for i in range(6)]
    publisher = DeadReckoningPublisher(world.count, table=world.table, candidates=())
    publisher.decide(0.0, world.position, world.orientation, world.linear_velocity,
                     world.angular_velocity)
    world.remove([ids[1], ids[3]])
    world.add_body(shapes.sphere(0.1), (9.0, 0.0, 0.0))
    assert publisher.count == world.count == 5
    np.testing.assert_array_equal(publisher.published.position[:4], world.position[:4])
    assert publisher._fresh.tolist() == [False] * 4 + [True]  # the new body publishes next
