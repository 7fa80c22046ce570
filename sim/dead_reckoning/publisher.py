"""Sender side of dead reckoning: which entities must send an Entity State update this tick.

The publisher keeps, per entity, the state it last published (exactly what receivers
extrapolate from) and compares that extrapolation with the true state every tick, for all
entities at once. An entity publishes when its position error exceeds its position
threshold (DIS default 1 m), its orientation error exceeds its orientation threshold
(3 degrees), its heartbeat is due (5 s), or the caller flags a discontinuous change
(created, teleported, appearance changed).

Algorithm policy ("shadow models"): besides the algorithm it publishes with, each adaptive
entity dead-reckons the same published state with every candidate algorithm and records
when each of them would have crossed a threshold. At the next publication the entity
switches to the candidate that would have lasted longest (ties: the algorithm it has,
then the lowest peak error, then the earlier, simpler candidate). The shadows of a large
world are scored in slices, a bounded number of entities per tick. Uniform motion
keeps FPW, accelerating and falling bodies move to RVW, steady turns to the body-axis
models, spinning bodies to a rotating model, because that is what the recent past rewarded;
a single interval of history is enough and costs one extrapolation per candidate per
scored entity. Entities flagged non-adaptive keep their algorithm.
Acceleration, when the caller does not supply it, is the median of the last three
finite-difference accelerations, so a single-tick spike (a bounce) does not enter an update.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntFlag

import numpy as np

from dve.sim.dead_reckoning.models import (
    DeadReckoningError,
    DRAlgorithm,
    DRState,
    dr_parameters,
    validate_algorithms,
)
from dve.sim.orientation import half_angle_cos
from dve.sim.physics.geometry import norm
from dve.sim.physics.world import BodyKind
from dve.sim.table import ROWS, Column, ColumnSpec, RowTable

DEFAULT_POSITION_THRESHOLD = 1.0  # m
DEFAULT_ORIENTATION_THRESHOLD = math.radians(3.0)
DEFAULT_HEARTBEAT = 5.0  # s

#: Candidates of the shadow policy, simplest first (the order breaks ties).
#: Ticks over which every entity's shadow models get scored once (see ``_score_shadows``).
DEFAULT_SHADOW_STRIDE = 4
#: Entities whose shadow models are scored per tick at most (about): bounds the cost.
DEFAULT_SHADOW_BUDGET = 500
#: Fractional part of the golden ratio: row * it mod 1 spreads rows evenly over [0, 1).
_GOLDEN = 0.6180339887498949
#: Peak error of a shadow not scored since its entity last published.
_UNSCORED = -1.0
#: Orientation thresholds (rad) below which a resting entity's rounding errors could count
#: as a turn: such entities are always dead-reckoned in full (see ``_live_rows``).
_FINEST_ANGLE = 1e-6

DEFAULT_CANDIDATES: tuple[DRAlgorithm, ...] = (
    DRAlgorithm.FPW,
    DRAlgorithm.RPW,
    DRAlgorithm.RVW,
    DRAlgorithm.RPB,
    DRAlgorithm.RVB,
)


class PublishReason(IntFlag):
    """Why an entity publishes; several can hold at once."""

    NONE = 0
    POSITION = 1
    ORIENTATION = 2
    HEARTBEAT = 4
    DISCONTINUITY = 8


def algorithm_for_body_kind(kind: np.ndarray) -> np.ndarray:
    """Starting algorithm per simulation body kind: static bodies never move (make them
    non-adaptive too), dynamic ones fall and collide (second order), kinematic ones
    (avatars, driven objects) mostly move steadily and turn."""
    table = np.zeros(max(BodyKind) + 1, np.int8)
    table[BodyKind.STATIC] = DRAlgorithm.STATIC
    table[BodyKind.DYNAMIC] = DRAlgorithm.RVW
    table[BodyKind.KINEMATIC] = DRAlgorithm.RPW
    return table[np.asarray(kind, dtype=np.intp)]


@dataclass
class PublishDecision:
    """The rows that publish this tick, why, and the states to put in their PDUs."""

    rows: np.ndarray  # (M,) int, ascending
    reasons: np.ndarray  # (M,) uint8, PublishReason bits
    state: DRState  # M rows, in the order of ``rows``


@dataclass
class _Shadow:
    """Per candidate and entity: the candidate's parameters and how it has done so far."""

    velocity: np.ndarray  # (C, N, 3)
    acceleration: np.ndarray  # (C, N, 3)
    cross_time: np.ndarray  # (C, N): seconds after publication of the first crossing, inf
    peak: np.ndarray  # (C, N): largest error / threshold seen


#: The published state's columns (a :class:`DRState` over the table's rows).
_PUBLISHED = ("algorithm", "time", "position", "orientation", "velocity", "acceleration",
              "angular_velocity")
#: The shadow columns, candidate-major (:class:`_Shadow`).
_SHADOW = ("shadow_velocity", "shadow_acceleration", "cross_time", "peak")


def _columns(candidates: int) -> dict[str, ColumnSpec]:
    """The publisher's column group; the fills are what a new entity starts with (it
    publishes on its first tick, its settings are the defaults until :meth:`configure`)."""
    empty = DRState.empty(1)
    return {
        "algorithm": (np.int8, (), DRAlgorithm.FPW),
        "adaptive": (bool, (), True),
        "position_threshold": (float, (), DEFAULT_POSITION_THRESHOLD),
        "orientation_threshold": (float, (), DEFAULT_ORIENTATION_THRESHOLD),
        "heartbeat": (float, (), DEFAULT_HEARTBEAT),
        **{f"published_{k}": (v.dtype, v.shape[1:], v[0]) for k, v in empty.fields().items()},
        "_fresh": (bool, (), True),  # never published: must publish (created)
        "_published_wall": (float, (), -np.inf),  # wall-clock time of the last publication
        "_first_beat": (bool, (), True),  # not published since its creation update
        "_motionless": (bool, (), False),  # published with zero velocities and acceleration
        "_prev_time": (float, (), np.nan),
        "_prev_velocity": (float, (3,), 0.0),
        "accel_history": (float, (3, ROWS, 3), 0.0),
        "shadow_velocity": (float, (candidates, ROWS, 3), 0.0),
        "shadow_acceleration": (float, (candidates, ROWS, 3), 0.0),
        "cross_time": (float, (candidates, ROWS), np.inf),
        "peak": (float, (candidates, ROWS), _UNSCORED),
    }


class DeadReckoningPublisher:
    """Publication decisions for ``count`` entities whose rows follow the caller's world.

    The columns are a group on a :class:`~dve.sim.table.RowTable`: the publisher's own, or
    the caller's world table (``table=world.table``), whose adds and removes then keep the
    publisher aligned with the world without the caller doing anything but
    :meth:`configure` new rows. Thresholds, heartbeat, algorithm and the adaptive flag are
    public per-entity arrays the caller may set per entity kind.
    """

    algorithm = Column("_dr")
    adaptive = Column("_dr")
    position_threshold = Column("_dr")
    orientation_threshold = Column("_dr")
    heartbeat = Column("_dr")
    _fresh = Column("_dr")
    _published_wall = Column("_dr")
    _first_beat = Column("_dr")
    _motionless = Column("_dr")
    _prev_time = Column("_dr")
    _prev_velocity = Column("_dr")

    def __init__(
        self,
        count: int,
        algorithm: DRAlgorithm | np.ndarray = DRAlgorithm.FPW,
        *,
        adaptive: bool | np.ndarray = True,
        candidates: Sequence[DRAlgorithm] = DEFAULT_CANDIDATES,
        position_threshold: float | np.ndarray = DEFAULT_POSITION_THRESHOLD,
        orientation_threshold: float | np.ndarray = DEFAULT_ORIENTATION_THRESHOLD,
        heartbeat: float | np.ndarray = DEFAULT_HEARTBEAT,
        shadow_stride: int = DEFAULT_SHADOW_STRIDE,
        shadow_budget: int = DEFAULT_SHADOW_BUDGET,
        table: RowTable | None = None,
    ) -> None:
        if shadow_stride < 1 or shadow_budget < 1:
            raise DeadReckoningError(f"shadow_stride and shadow_budget must be at least 1, "
                                     f"got {shadow_stride} and {shadow_budget}")
        self.candidates = np.array(candidates, np.int8)
        self.shadow_stride = shadow_stride
        self.shadow_budget = shadow_budget
        self._ticks = 0
        if table is None:
            table = RowTable(max(count, 1))
            table.add(count)
        elif table.count != count:
            raise DeadReckoningError(f"{count} entities for a table of {table.count} rows")
        self.table = table
        self._dr = table.register("dead_reckoning", _columns(len(self.candidates)))
        self._views: tuple[int, DRState, _Shadow] | None = None
        self.configure(
            np.arange(count),
            algorithm,
            adaptive=adaptive,
            position_threshold=position_threshold,
            orientation_threshold=orientation_threshold,
            heartbeat=heartbeat,
        )

    @property
    def count(self) -> int:
        return self.table.count

    def _state_views(self) -> tuple[int, DRState, _Shadow]:
        """The published state and the shadows as views of the columns, made again only
        when the table's rows changed (a tick uses them many times)."""
        views = self._views
        if views is None or views[0] != self.table.version:
            dr = self._dr
            views = self._views = (
                self.table.version,
                DRState(*(dr[f"published_{name}"] for name in _PUBLISHED)),
                _Shadow(*(dr[name] for name in _SHADOW)),
            )
        return views

    @property
    def published(self) -> DRState:
        """What receivers extrapolate from, per row (views of the columns)."""
        return self._state_views()[1]

    @property
    def _accel_history(self) -> np.ndarray:
        """(3, N, 3): the ring of the last three accelerations, oldest overwritten first."""
        return self._dr["accel_history"]

    @property
    def _shadow(self) -> _Shadow:
        return self._state_views()[2]

    # ------------------------------------------------------------------ rows
    def add(
        self,
        n: int,
        algorithm: DRAlgorithm | np.ndarray = DRAlgorithm.FPW,
        *,
        adaptive: bool | np.ndarray = True,
        position_threshold: float | np.ndarray = DEFAULT_POSITION_THRESHOLD,
        orientation_threshold: float | np.ndarray = DEFAULT_ORIENTATION_THRESHOLD,
        heartbeat: float | np.ndarray = DEFAULT_HEARTBEAT,
    ) -> np.ndarray:
        """Append ``n`` entities (they publish on their first tick); returns their rows."""
        rows = self.table.add(n)
        self.configure(rows, algorithm, adaptive=adaptive,
                       position_threshold=position_threshold,
                       orientation_threshold=orientation_threshold, heartbeat=heartbeat)
        return rows

    def configure(
        self,
        rows: np.ndarray,
        algorithm: DRAlgorithm | np.ndarray = DRAlgorithm.FPW,
        *,
        adaptive: bool | np.ndarray = True,
        position_threshold: float | np.ndarray = DEFAULT_POSITION_THRESHOLD,
        orientation_threshold: float | np.ndarray = DEFAULT_ORIENTATION_THRESHOLD,
        heartbeat: float | np.ndarray = DEFAULT_HEARTBEAT,
    ) -> None:
        """Set the settings of rows just added to the table (by :meth:`add`, or by the
        world that shares it)."""
        algorithms = np.asarray(algorithm, np.int8)
        validate_algorithms(np.atleast_1d(algorithms))
        self.algorithm[rows] = algorithms
        self.adaptive[rows] = adaptive
        self.position_threshold[rows] = position_threshold
        self.orientation_threshold[rows] = orientation_threshold
        self.heartbeat[rows] = heartbeat

    def remove(self, rows: np.ndarray | Sequence[int]) -> None:
        """Drop rows from the table (every group on it): the last surviving rows move into
        the holes, in order, as :meth:`dve.sim.physics.world.World.remove` does. A world
        sharing the table removes its bodies through :meth:`World.remove` instead."""
        self.table.remove(rows)

    # ------------------------------------------------------------------ the tick
    def decide(
        self,
        now: float,
        position: np.ndarray,
        orientation: np.ndarray,
        velocity: np.ndarray,
        angular_velocity: np.ndarray,
        acceleration: np.ndarray | None = None,
        discontinuous: np.ndarray | None = None,
        wall: float | None = None,
    ) -> PublishDecision:
        """Compare every entity's true state at ``now`` with what receivers believe.

        Velocities, acceleration and angular velocity are in world axes (as the physics
        keeps them); rows that publish have their published state replaced, so the call
        both decides and records. ``wall`` is the wall-clock time where simulated time can
        run slower (an overloaded server): receivers time entities out by the wall clock,
        so the heartbeat is due by whichever of the two clocks says so first.
        """
        if len(position) != self.count:
            raise DeadReckoningError(f"{len(position)} states for {self.count} entities")
        jump = self._fresh.copy()
        if discontinuous is not None:
            jump |= discontinuous
        history = self._acceleration_history(now, velocity, jump)

        live = self._live_rows(position, orientation, jump)
        age = now - self.published.time
        reasons = np.zeros(self.count, np.uint8)
        if live.shape[0]:
            reasons[live] = self._errors(now, position, orientation, live)
        beat = self._heartbeat_limit()
        due = age >= beat
        if wall is not None:
            due |= wall - self._published_wall >= beat
        reasons[due] |= np.uint8(PublishReason.HEARTBEAT)
        reasons[jump] |= np.uint8(PublishReason.DISCONTINUITY)

        self._score_shadows(now, position, orientation, age, live)
        rows = np.flatnonzero(reasons)
        if rows.size:
            scored = self._shadow.peak[0, rows] != _UNSCORED if len(self.candidates) else True
            switch = rows[self.adaptive[rows] & ~jump[rows] & scored]
            self.algorithm[switch] = self._best_candidate(switch, age[switch])
            accel = _median_of_three(history[:, rows]) if acceleration is None \
                else acceleration[rows]
            self._record(now, rows, position, orientation, velocity, accel, angular_velocity)
        self._mark_published(rows, wall)
        return PublishDecision(rows, reasons[rows], self.published.take(rows))

    def publish_now(
        self,
        now: float,
        rows: np.ndarray,
        position: np.ndarray,
        orientation: np.ndarray,
        velocity: np.ndarray,
        angular_velocity: np.ndarray,
        wall: float | None = None,
    ) -> PublishDecision:
        """Publish ``rows`` at once, ahead of this tick's :meth:`decide`: news somebody waits
        for (a client's avatar answering its intent). As at a discontinuity their algorithm
        stays and their acceleration history restarts (their velocity just jumped); the
        tick's :meth:`decide` then finds them freshly published. Arrays are whole-world."""
        rows = np.unique(np.asarray(rows, np.int64))
        if rows.size:
            self._record(now, rows, position, orientation, velocity, np.zeros((len(rows), 3)),
                         angular_velocity)
            self._accel_history[:, rows] = 0.0
            self._prev_velocity[rows] = velocity[rows]
            self._prev_time[rows] = now
            self._mark_published(rows, wall)
        reasons = np.full(len(rows), PublishReason.DISCONTINUITY, np.uint8)
        return PublishDecision(rows, reasons, self.published.take(rows))

    def _mark_published(self, rows: np.ndarray, wall: float | None) -> None:
        """Creation and wall-clock bookkeeping of rows just published: a row's first
        publication keeps its staggered first heartbeat, any later one ends it."""
        self._first_beat[rows[~self._fresh[rows]]] = False
        self._fresh[rows] = False
        if wall is not None:
            self._published_wall[rows] = wall

    def _heartbeat_limit(self) -> np.ndarray:
        """Each entity's heartbeat interval; the first one after creation is shortened to a
        staggered fraction of it, spread evenly over (0, 1].

        Entities created together (a world loaded at start) would otherwise all beat in the
        same tick every interval, a burst of the whole world's Entity State that stalls the
        tick and every receiver; staggered once, they stay spread, since each heartbeat
        counts from that entity's previous update.
        """
        if not self._first_beat.any():
            return self.heartbeat  # the usual case once every entity has beaten once
        spread = 1.0 - (np.arange(self.count) * _GOLDEN) % 1.0
        return np.where(self._first_beat, self.heartbeat * spread, self.heartbeat)

    def _acceleration_history(self, now: float, velocity: np.ndarray,
                              jump: np.ndarray) -> np.ndarray:
        """The last three finite-difference accelerations of every entity, in a ring (the
        newest overwrites the oldest: their median does not care about the order).

        Their median (taken only for the rows that publish) rejects the one-tick spike of
        a contact impulse.
        """
        dt = now - self._prev_time
        ok = np.isfinite(dt) & (dt > 0.0) & ~jump
        hist = self._accel_history
        latest = hist[self._ticks % 3]
        np.divide(velocity - self._prev_velocity, dt[:, None], out=latest, where=ok[:, None])
        latest[~ok] = 0.0
        hist[:, jump] = 0.0
        self._prev_velocity = velocity
        self._prev_time = float(now)
        return hist

    def _errors(self, now: float, position: np.ndarray, orientation: np.ndarray,
                live: np.ndarray) -> np.ndarray:
        """POSITION and ORIENTATION bits of the ``live`` rows: what receivers extrapolate
        from the published states against the true ones."""
        every = live.shape[0] == self.count
        rows = slice(None) if every else live  # no gathers when everything moves
        published = self.published if every else self.published.take(live)
        believed_p, believed_q = published.at(now)
        pos_err = norm(believed_p - position[rows])
        thr = self.orientation_threshold[rows]  # angle > thr <=> cos(angle/2) < cos(thr/2)
        turned = half_angle_cos(believed_q, orientation[rows]) < np.where(  # (no cos of inf)
            thr < np.pi, np.cos(0.5 * np.minimum(thr, np.pi)), -1.0)
        bits = np.zeros(live.shape[0], np.uint8)
        bits[pos_err > self.position_threshold[rows]] |= np.uint8(PublishReason.POSITION)
        bits[turned] |= np.uint8(PublishReason.ORIENTATION)
        return bits

    def _live_rows(self, position: np.ndarray, orientation: np.ndarray,
                   jump: np.ndarray) -> np.ndarray:
        """The rows whose dead-reckoning error must be computed this tick (ascending).

        The others rest: published motionless and still exactly at the published pose.
        Their extrapolation is the published pose whatever the time, so their error is
        zero (up to the rounding of a quaternion, far below ``_FINEST_ANGLE``) and their
        shadows' errors are constants: scored once after a publication, scoring them again
        changes nothing. Only heartbeats and discontinuities make them publish.
        """
        p = self.published
        resting = self._motionless & ~jump & (self.orientation_threshold >= _FINEST_ANGLE)
        resting &= (position == p.position).all(axis=1)
        resting &= (orientation == p.orientation).all(axis=1)
        return np.flatnonzero(~resting)

    def _score_shadows(self, now, position, orientation, age, live) -> None:
        """Score a slice of the entities, a different one each tick: every
        ``shadow_stride``-th, or sparser so that at most about ``shadow_budget`` are
        scored per tick; of the resting ones (not in ``live``) only those not scored since
        they last published (see :meth:`_live_rows`).

        Each candidate costs an extrapolation per scored entity, so a large world scores
        its shadows in slices at a bounded cost per tick; an entity is then sampled at the
        tick rate over the stride, which is fine for choosing an algorithm (a 10,000-entity
        world at 60 Hz scores each entity 3 times a second), and one not scored since it
        last published keeps its algorithm.
        """
        self._ticks += 1
        if not len(self.candidates):
            return
        adaptive = np.flatnonzero(self.adaptive)  # static props never switch: not scored
        stride = max(self.shadow_stride, -(-adaptive.shape[0] // self.shadow_budget))
        rows = adaptive[self._ticks % stride::stride]
        s = self._shadow
        if live.shape[0] < self.count:
            scoring = np.zeros(self.count, bool)
            scoring[live] = True
            rows = rows[scoring[rows] | (s.peak[0, rows] == _UNSCORED)]
            if not rows.shape[0]:
                return
        c, k = len(self.candidates), rows.shape[0]
        pub = self.published

        # every candidate in one extrapolation (candidate-major rows): one call's fixed
        # cost instead of one per candidate, most of the cost at a few hundred rows
        p, q = DRState(np.repeat(self.candidates, k), _each(pub.time[rows], c),
                       _each(pub.position[rows], c), _each(pub.orientation[rows], c),
                       s.velocity[:, rows].reshape(c * k, 3),
                       s.acceleration[:, rows].reshape(c * k, 3),
                       _each(pub.angular_velocity[rows], c)).at(now)
        # the true states broadcast over the candidates (the same differences and ratios as
        # against copies of them, without the copies)
        moved = (p.reshape(c, k, 3) - position[rows]).reshape(c * k, 3)
        err = np.maximum(
            norm(moved).reshape(c, k) / self.position_threshold[rows],
            2.0 * np.arccos(np.minimum(
                half_angle_cos(q, _each(orientation[rows], c)), 1.0)).reshape(c, k)
            / self.orientation_threshold[rows],
        )
        cross = s.cross_time[:, rows]
        crossed = (err > 1.0) & np.isinf(cross)
        s.cross_time[:, rows] = np.where(crossed, age[rows], cross)
        s.peak[:, rows] = np.maximum(s.peak[:, rows], err)

    def _best_candidate(self, rows: np.ndarray, age: np.ndarray) -> np.ndarray:
        """The candidate that lasted longest; the current algorithm wins ties (hysteresis:
        a few samples that cannot tell the candidates apart never cause a switch)."""
        if not len(self.candidates):
            return self.algorithm[rows]
        s = self._shadow
        cross = s.cross_time[:, rows]
        lasted = np.where(np.isinf(cross), age + (1.0 - np.minimum(s.peak[:, rows], 1.0)), cross)
        best = np.argmax(lasted, axis=0)
        current = self.algorithm[rows]
        is_current = self.candidates[:, None] == current[None, :]
        has_current = is_current.any(axis=0)
        current_lasted = np.where(is_current, lasted, -np.inf).max(axis=0)
        keep = has_current & (current_lasted >= lasted[best, np.arange(rows.shape[0])])
        return np.where(keep, current, self.candidates[best])

    def _record(self, now, rows, position, orientation, velocity, accel, angular_velocity) -> None:
        """Publish ``rows`` (``accel`` holds those rows only)."""
        q = orientation[rows]
        v_world, a_world, w_world = velocity[rows], accel, angular_velocity[rows]
        v, a, w_body = dr_parameters(self.algorithm[rows], q, v_world, a_world, w_world)
        self._motionless[rows] = ~(v.any(axis=1) | a.any(axis=1) | w_body.any(axis=1))
        self.published.put(
            rows,
            DRState(
                self.algorithm[rows],
                np.full(len(rows), float(now)),
                position[rows].astype(float),
                q.astype(float),
                v,
                a,
                w_body,
            ),
        )
        s = self._shadow
        c, k = len(self.candidates), len(rows)
        if c:  # every candidate's parameters in one call (candidate-major rows)
            cv, ca, _ = dr_parameters(np.repeat(self.candidates, k), _each(q, c),
                                      _each(v_world, c), _each(a_world, c), _each(w_world, c))
            s.velocity[:, rows] = cv.reshape(c, k, 3)
            s.acceleration[:, rows] = ca.reshape(c, k, 3)
        s.cross_time[:, rows] = np.inf
        s.peak[:, rows] = _UNSCORED


def _each(values: np.ndarray, copies: int) -> np.ndarray:
    """The rows of ``values`` once per candidate, candidate-major: ``np.tile`` along the first
    axis, without its fixed cost (several times a concatenation's on a tick's few rows)."""
    return np.concatenate((values,) * copies)


def _median_of_three(values: np.ndarray) -> np.ndarray:
    """Element-wise median along axis 0 of length 3 (``np.median`` sorts; this does not)."""
    a, b, c = values
    return np.maximum(np.minimum(a, b), np.minimum(np.maximum(a, b), c))
