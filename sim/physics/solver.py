"""Impulse-based contact resolution (seed ch. 6.3.2), vectorized over contacts.

Sequential impulses (projected Gauss-Seidel) with *graph colouring*: contacts are split
into colours so that no two contacts of one colour share a moving body; a colour is then
solved as one batch of array operations with exact Gauss-Seidel semantics, and the loop
runs over solver iterations and colours only. Odd iterations visit the colours in reverse
(symmetric Gauss-Seidel): a fixed order biases the impulses of a face's contact points
towards the ones solved last, and a tall stack slowly walks sideways. The colouring is
itself vectorized (greedy first fit in rounds of local minima of a fixed pseudo-random
priority), so it is deterministic.
Accumulated impulses are clamped (non-negative normal, Coulomb cone for friction) and
carried to the next step for warm starting.

Contacts with a gap (negative depth) are speculative: they allow the bodies to close the
gap within the step but no further, which is also the continuous collision check for fast
bodies. Penetration beyond ``slop`` is removed by a Baumgarte bias. Restitution is applied
in a separate pass from the approach speed measured before the solve, and the position of
a bouncing body is corrected for the time of impact inside the step. Rolling resistance
(:mod:`rolling`) is another pass after the sub-steps, over the same colours.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dve.sim import quat
from dve.sim.physics.contacts import Contacts
from dve.sim.physics.geometry import cross, dot
from dve.sim.physics.rolling import pair_coefficients, resist_rolling
from dve.sim.physics.world import DYNAMIC, World

_TINY = 1e-30  # N s: tangent impulses below this count as zero (no overflow in 1/mag)


@dataclass(frozen=True)
class SolverConfig:
    """Iteration counts and stabilisation constants."""

    substeps: int = 8
    iterations: int = 2  # colour sweeps per sub-step
    restitution_iterations: int = 4
    rolling_iterations: int = 2  # sweeps of the rolling-resistance pass (sim/physics/rolling.py)
    baumgarte: float = 0.2
    slop: float = 0.001
    max_push_speed: float = 1.0  # m/s cap of the penetration-removal velocity
    restitution_threshold: float = 0.5  # m/s approach speed below which contacts do not bounce
    warm_start: float = 1.0  # fraction of last step's impulses applied up front
    match_distance: float = 0.02  # m: a contact this close to last step's inherits its impulse


@dataclass
class SolverCache:
    """Impulses of the previous step, sorted by body pair, for warm starting.

    Contacts are matched by pair and by their anchor point in body ``a``'s frame rather
    than by feature codes: clipping creates and drops points as boxes shift by fractions of
    a millimetre, and a lost match makes a resting stack rock.
    """

    pair: np.ndarray
    anchor: np.ndarray  # (m, 3) contact point in the frame of body a
    impulse: np.ndarray  # (m, 3): normal, tangent 1, tangent 2
    coloring: Coloring | None = None  # the last step's colours, with what they came from

    @staticmethod
    def empty() -> SolverCache:
        return SolverCache(np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)))


@dataclass
class SolveResult:
    """Per-contact outcome of the solve (used for events and statistics)."""

    normal_impulse: np.ndarray
    relative_velocity: np.ndarray  # before the solve, b relative to a, at the contact
    displacement: np.ndarray  # (n, 3) per body over the step (incl. time-of-impact fix)
    rotation: np.ndarray  # (n, 3) per body: rotation vector over the step
    linear_velocity: np.ndarray  # (n, 3) per body at the end of the step
    angular_velocity: np.ndarray  # (n, 3)


def pair_keys(ids_a: np.ndarray, ids_b: np.ndarray) -> np.ndarray:
    """One int64 per body pair (entity ids below 2**31)."""
    return (ids_a.astype(np.int64) << 32) | ids_b.astype(np.int64)


def match_previous(pair: np.ndarray, anchor: np.ndarray, cache: SolverCache,
                   tolerance: float) -> np.ndarray:
    """For each contact, the row of the nearest same-pair contact in ``cache`` or -1."""
    m = pair.shape[0]
    out = np.full(m, -1)
    if cache.pair.shape[0] == 0 or m == 0:
        return out
    start = np.searchsorted(cache.pair, pair, side="left")
    count = np.searchsorted(cache.pair, pair, side="right") - start
    new = np.repeat(np.arange(m), count)
    old = np.repeat(start, count) + (np.arange(new.shape[0])
                                     - np.repeat(np.cumsum(count) - count, count))
    if new.shape[0] == 0:
        return out
    diff = anchor[new] - cache.anchor[old]
    d2 = np.einsum("ij,ij->i", diff, diff)
    # Candidates are grouped by contact (``new`` ascending): the first nearest of each group.
    has = count > 0
    low = np.minimum.reduceat(d2, (np.cumsum(count) - count)[has])
    hit = np.flatnonzero(d2 == np.repeat(low, count[has]))
    first = np.ones(hit.shape[0], dtype=bool)
    first[1:] = new[hit[1:]] != new[hit[:-1]]
    best = hit[first]
    ok = d2[best] < tolerance * tolerance
    out[new[best[ok]]] = old[best[ok]]
    return out


def tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents per normal, chosen deterministically."""
    helper = np.where((np.abs(n[:, 0]) < 0.57)[:, None], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0])
    t1 = cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    return t1, cross(n, t1)


class _Bodies:
    """Velocities and inverse mass of the rows taking part in the solve (``rows`` of the
    world, in that order: the bodies touched by a contact).

    Linear and angular velocity live side by side in one ``(n, 6)`` array ``u`` (``v`` and
    ``w`` are views of it) so a sweep gathers and scatters both with one index operation.
    """

    def __init__(self, world: World, rows: np.ndarray) -> None:
        moving = ((world.kind == DYNAMIC) & world.awake)[rows]
        self.n = rows.shape[0]
        self.u = np.concatenate((world.linear_velocity[rows], world.angular_velocity[rows]),
                                axis=1)
        self.v = self.u[:, :3]
        self.w = self.u[:, 3:]
        self.inv_mass = np.where(moving, world.inv_mass[rows], 0.0)
        r = quat.to_matrix(world.orientation[rows])
        inv_i = np.where(moving[:, None], world.inv_inertia[rows], 0.0)
        self.inv_inertia = (r * inv_i[:, None, :]) @ r.transpose(0, 2, 1)

    def response(self, a: np.ndarray, b: np.ndarray, ra: np.ndarray, rb: np.ndarray,
                 impulse: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Velocity change of every body from impulses at contacts (summed by bincount)."""
        idx = np.concatenate((a, b))
        lin = np.concatenate((-impulse, impulse))
        ang = np.concatenate((-cross(ra, impulse), cross(rb, impulse)))
        dp = np.stack([np.bincount(idx, lin[:, k], self.n) for k in range(3)], axis=1)
        dl = np.stack([np.bincount(idx, ang[:, k], self.n) for k in range(3)], axis=1)
        return dp * self.inv_mass[:, None], np.einsum("nij,nj->ni", self.inv_inertia, dl)

    def relative_velocity(self, a: np.ndarray, b: np.ndarray, ra: np.ndarray,
                          rb: np.ndarray) -> np.ndarray:
        return (self.v[b] + cross(self.w[b], rb)) - (self.v[a] + cross(self.w[a], ra))


def color_batches(a: np.ndarray, b: np.ndarray, moving: np.ndarray) -> list[np.ndarray]:
    """Split contacts into batches in which no moving body appears twice.

    Greedy first fit (Jones-Plassmann): each round takes the contacts that come first among
    the uncoloured ones at each of their moving bodies (so they share none) and gives each
    the lowest colour that none of its bodies' contacts has yet. Contacts between busier
    bodies come first, ties in a fixed pseudo-random order (few rounds, deterministic).
    Every colour is a sweep of every sub-step iteration, so fewer colours for the same
    contacts is less work: a chain of balls on a ramp gets 3, its largest degree (its
    ball-ball contacts take at most 3 colours, and each ball's ramp contact one its two
    ball-ball contacts left free), where a new colour per round gave 5.
    """
    m = a.shape[0]
    if m == 0:
        return []
    n = moving.shape[0]
    # Static and sleeping bodies never conflict: they all map to a spare row n, whose
    # colours are never taken and whose priority never wins.
    a, b = np.where(moving[a], a, n), np.where(moving[b], b, n)
    degree = np.bincount(np.concatenate((a, b)), minlength=n + 1)
    degree[n] = 0
    shuffle = (np.arange(m, dtype=np.uint64) * np.uint64(2654435761)) % np.uint64(2**32)
    prio = np.empty(m, dtype=np.int64)
    prio[np.lexsort((shuffle, -(degree[a] + degree[b])))] = np.arange(m)
    color = np.empty(m, dtype=np.int64)
    taken = np.zeros((n + 1, 1), dtype=bool)  # taken[body, colour]: a contact of body has it
    left = np.arange(m)
    while left.shape[0]:
        la, lb, lp = a[left], b[left], prio[left]
        best = np.full(n + 1, m, dtype=np.int64)
        np.minimum.at(best, la, lp)
        np.minimum.at(best, lb, lp)
        best[n] = m
        first = (best[la] >= lp) & (best[lb] >= lp)  # (best <= lp at a moving body)
        sel, sa, sb = left[first], la[first], lb[first]
        used = taken[sa] | taken[sb]
        if used.all(axis=1).any():  # some contact needs a colour no body has used yet
            taken = np.concatenate((taken, np.zeros((n + 1, 1), dtype=bool)), axis=1)
            used = np.concatenate((used, np.zeros((sel.shape[0], 1), dtype=bool)), axis=1)
        lowest = np.argmin(used, axis=1)  # the lowest colour free at both bodies
        color[sel] = lowest
        taken[sa, lowest] = True
        taken[sb, lowest] = True
        taken[n] = False
        left = left[~first]
    return [np.flatnonzero(color == k) for k in range(int(color.max()) + 1)]


@dataclass(frozen=True)
class Coloring:
    """The colours :func:`color_batches` gave contacts ``a``/``b`` (indices into the solve's
    bodies) between ``moving`` bodies.

    Contacts at rest or rolling steadily are the same pairs in the same order step after
    step, so :meth:`of` hands back the last colouring for the same input (it is a function
    of the input alone) instead of colouring again.
    """

    a: np.ndarray
    b: np.ndarray
    moving: np.ndarray
    colors: list[np.ndarray]

    @staticmethod
    def of(a: np.ndarray, b: np.ndarray, moving: np.ndarray,
           last: Coloring | None) -> Coloring:
        if (last is not None and np.array_equal(last.a, a) and np.array_equal(last.b, b)
                and np.array_equal(last.moving, moving)):
            return last
        return Coloring(a, b, moving, color_batches(a, b, moving))


class _Jacobians:
    """Per-contact Jacobian rows for the normal and both tangents, stacked as ``(m, 3, 3)``
    (contact, direction, xyz), plus the rows pre-multiplied by the inverse inertia.

    ``row`` and ``push`` fuse them over both bodies' ``(v, w)`` into ``(m, 3, 12)``: the
    relative speed along the three directions is ``row @ [u_a, u_b]`` and an impulse
    change ``delta`` changes ``[u_a, u_b]`` by ``delta @ push``.
    """

    def __init__(self, bodies: _Bodies, a: np.ndarray, b: np.ndarray, ra: np.ndarray,
                 rb: np.ndarray, n: np.ndarray, t1: np.ndarray, t2: np.ndarray) -> None:
        self.d = np.stack((n, t1, t2), axis=1)
        self.ca = cross(ra[:, None, :], self.d)
        self.cb = cross(rb[:, None, :], self.d)
        # ia[m, k] = I_a^-1 ca[m, k] as a batched matmul (much faster than einsum here).
        self.ia = self.ca @ bodies.inv_inertia[a].transpose(0, 2, 1)
        self.ib = self.cb @ bodies.inv_inertia[b].transpose(0, 2, 1)
        ma, mb = bodies.inv_mass[a][:, None], bodies.inv_mass[b][:, None]
        k = (ma + mb + np.einsum("mkj,mkj->mk", self.ca, self.ia)
             + np.einsum("mkj,mkj->mk", self.cb, self.ib))
        self.k = np.where(k > 1e-12, 1.0 / np.where(k > 1e-12, k, 1.0), 0.0)
        self.row = np.concatenate((-self.d, -self.ca, self.d, self.cb), axis=2)
        #: ``normal @ [q_a, q_b]`` is how far the contact closed for motions ``q`` = (x, θ)
        #: (n . (x_b + θ_b × r_b - x_a - θ_a × r_a), as θ . (r × n) = n . (θ × r))
        self.normal = np.ascontiguousarray(self.row[:, 0])
        self.push = np.concatenate((-self.d * ma[..., None], -self.ia, self.d * mb[..., None],
                                    self.ib), axis=2)


class _Batch:
    """Solves colour batches of contacts in place (velocities and accumulated impulses)."""

    def __init__(self, bodies: _Bodies, a: np.ndarray, b: np.ndarray, ra: np.ndarray,
                 rb: np.ndarray, n: np.ndarray, t1: np.ndarray, t2: np.ndarray,
                 mu: np.ndarray) -> None:
        self.bodies, self.a, self.b, self.mu = bodies, a, b, mu
        self.ab = np.stack((a, b), axis=1)
        self.j = _Jacobians(bodies, a, b, ra, rb, n, t1, t2)
        # the (body, component) bin of each entry of a contact's (u_a, u_b), for bincount
        self.bins = (self.ab.reshape(-1)[:, None] * 6 + np.arange(6)).reshape(-1)

    def warm_start(self, lam: np.ndarray) -> None:
        """Apply the impulses ``lam`` of every contact at once (sums per body by bincount)."""
        du = np.matmul(lam[:, None, :], self.j.push)
        n = self.bodies.n
        # one bincount over (body, component) bins instead of one per component: each bin
        # sums the same values in the same order, so the sums are the same
        self.bodies.u += np.bincount(self.bins, du.reshape(-1), n * 6).reshape(n, 6)

    def part(self, i: slice | np.ndarray) -> _Part:
        """The rows of contacts ``i`` that a sweep reads, gathered once."""
        j = self.j
        # flat: take() gathers 5x faster than a 2-d index
        return _Part(i, self.ab[i].reshape(-1), j.row[i], j.push[i], j.k[i], self.mu[i])

    def sweep(self, p: _Part, lam: np.ndarray, target: np.ndarray,
              friction: bool = True) -> None:
        """One Gauss-Seidel update of the contacts of ``p`` (no moving body repeats in it).

        Static and sleeping bodies may repeat; their ``push`` rows are zero, so writing
        their unchanged velocity back more than once is harmless. A step sweeps each colour
        dozens of times: its :meth:`part` is gathered once, so each sweep is only the
        arithmetic (most of its cost on a few contacts is per call).
        """
        u = self.bodies.u
        uab = u.take(p.ab, axis=0).reshape(-1, 12)
        np.matmul(p.row, uab[:, :, None], out=p.speed)
        np.subtract(p.speed_n, target, out=p.speed_n)
        old = lam[p.rows]  # a view when ``rows`` is a slice: read before ``lam`` is written
        new = np.multiply(p.speed[:, :, 0], p.k, out=p.new)
        np.subtract(old, new, out=new)
        np.maximum(p.new_n, 0.0, out=p.new_n)
        if friction:
            # Scale the tangent impulse back onto the Coulomb cone (1 inside it).
            mag = np.maximum(np.hypot(p.new_t[:, 0], p.new_t[:, 1], out=p.mag), _TINY,
                             out=p.mag)
            scale = np.divide(np.multiply(p.mu, p.new_n, out=p.scale), mag, out=p.scale)
            p.new_t *= np.minimum(scale, 1.0, out=scale)[:, None]
        else:
            p.new_t[...] = old[:, 1:]
        np.subtract(new, old, out=p.change)
        lam[p.rows] = new
        uab += np.matmul(p.change[:, None, :], p.push, out=p.du)[:, 0]
        u[p.ab] = uab.reshape(-1, 6)


class _Part:
    """One colour's contacts as a sweep reads them (see :meth:`_Batch.part`), and the
    sweep's working arrays: written in place (``out=``), so a sweep is its arithmetic and
    none of the indexing that would make views of fresh arrays, on a few contacts most of
    its cost. The arithmetic is the same operations in the same order: the same bits."""

    __slots__ = ("ab", "change", "du", "k", "mag", "mu", "new", "new_n", "new_t", "push", "row",
                 "rows", "scale", "speed", "speed_n")

    def __init__(self, rows: slice | np.ndarray, ab: np.ndarray, row: np.ndarray,
                 push: np.ndarray, k: np.ndarray, mu: np.ndarray) -> None:
        self.rows, self.ab, self.row, self.push, self.k, self.mu = rows, ab, row, push, k, mu
        m = k.shape[0]
        self.speed = np.empty((m, 3, 1))  # relative speed along normal, tangent 1, tangent 2
        self.speed_n = self.speed[:, 0, 0]
        self.new = np.empty((m, 3))  # the updated impulses
        self.new_n, self.new_t = self.new[:, 0], self.new[:, 1:]
        self.mag, self.scale = np.empty(m), np.empty(m)
        self.change = np.empty((m, 3))
        self.du = np.empty((m, 1, 12))


class _Targets:
    """Per-sub-step velocity targets from the contact depth re-estimated from motion."""

    def __init__(self, depth: np.ndarray, a: np.ndarray, b: np.ndarray, ra: np.ndarray,
                 rb: np.ndarray, n: np.ndarray, h: float, config: SolverConfig) -> None:
        self.depth, self.a, self.b, self.ra, self.rb, self.n = depth, a, b, ra, rb, n
        self.h, self.baumgarte, self.slop = h, config.baumgarte, config.slop
        self.max_push = config.max_push_speed

    def __call__(self, closing: np.ndarray) -> np.ndarray:
        """The targets once each contact has closed by ``closing`` (m) in this step."""
        depth = self.depth - closing
        push = np.minimum(self.baumgarte * np.maximum(depth - self.slop, 0.0) / self.h,
                          self.max_push)
        return np.where(depth < 0.0, depth / self.h, push)


def _substeps(batch: _Batch, colors: list[np.ndarray], lam: np.ndarray, gravity_dv: np.ndarray,
              target: _Targets, h: float, substeps: int, iterations: int
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The numpy sub-step loop: gravity, warm start, colour sweeps, motion.

    Contacts arrive sorted by colour, so each colour is a slice (views, no gathers).
    """
    bodies = batch.bodies
    spans = [slice(int(idx[0]), int(idx[-1]) + 1) for idx in colors]
    parts = [batch.part(span) for span in spans]
    total = np.zeros(lam.shape[0])
    motion = np.zeros((bodies.n, 6))  # displacement and rotation vector, laid out as ``u``
    ab = batch.ab.reshape(-1)
    for _ in range(substeps):
        bodies.v += gravity_dv
        goal = target(dot(batch.j.normal, motion.take(ab, axis=0).reshape(-1, 12)))
        batch.warm_start(lam)
        for it in range(iterations):
            for part in (parts if it % 2 == 0 else parts[::-1]):
                batch.sweep(part, lam, goal[part.rows])
        total += lam[:, 0]
        motion += bodies.u * h
    return total, motion[:, :3], motion[:, 3:]


def solve(world: World, contacts: Contacts, dt: float, config: SolverConfig,
          cache: SolverCache, backend: Any = None) -> tuple[SolveResult, SolverCache]:
    """Resolve all contacts over ``dt`` in sub-steps; gravity is applied here too.

    Contacts are detected once per step; each sub-step re-estimates every contact's depth
    from the bodies' motion so far, warm starts from the previous sub-step and runs a few
    colour sweeps. Many short sub-steps converge far better on tall stacks than the same
    number of iterations in one long step. Internally the contacts are reordered by colour
    (``order``); per-contact results are returned in the caller's order.
    """
    if not len(contacts):  # nothing touches (a tool in the air): the free motion, exactly
        free = _free_motion(world, dt, config.substeps)
        return SolveResult(np.zeros(0), np.zeros((0, 3)), free.displacement, free.rotation,
                           free.linear_velocity, free.angular_velocity), SolverCache.empty()
    rows = np.unique(np.concatenate((contacts.a, contacts.b)))
    bodies = _Bodies(world, rows)
    moving = bodies.inv_mass > 0.0
    coloring = Coloring.of(np.searchsorted(rows, contacts.a), np.searchsorted(rows, contacts.b),
                           moving, cache.coloring)
    raw_colors = coloring.colors
    order = np.concatenate(raw_colors) if raw_colors else np.zeros(0, np.int64)
    ends = np.cumsum([idx.shape[0] for idx in raw_colors]).astype(np.int64)
    colors = [np.arange(end - idx.shape[0], end) for idx, end in zip(raw_colors, ends,
                                                                        strict=True)]
    contacts = contacts.select(order)
    m = len(contacts)
    n = contacts.normal
    ra = contacts.point - world.position[contacts.a]
    rb = contacts.point - world.position[contacts.b]
    t1, t2 = tangent_basis(n) if m else (n.copy(), n.copy())
    mu = np.sqrt(world.friction[contacts.a] * world.friction[contacts.b])
    e = np.maximum(world.restitution[contacts.a], world.restitution[contacts.b])
    pair = pair_keys(world.id[contacts.a], world.id[contacts.b])
    anchor = np.einsum("mji,mj->mi", quat.to_matrix(world.orientation[contacts.a]), ra)
    a, b = np.searchsorted(rows, contacts.a), np.searchsorted(rows, contacts.b)  # into rows
    batch = _Batch(bodies, a, b, ra, rb, n, t1, t2, mu)
    h = dt / config.substeps
    gravity_dv = np.where(moving[:, None], world.gravity * h, 0.0)
    v_pre = bodies.relative_velocity(a, b, ra, rb)
    vn_pre = dot(v_pre, n)

    lam = np.zeros((m, 3))
    if config.warm_start > 0.0:
        prev = match_previous(pair, anchor, cache, config.match_distance)
        hit = prev >= 0
        lam[hit] = cache.impulse[prev[hit]] * config.warm_start
    target = _Targets(contacts.depth, a, b, ra, rb, n, h, config)
    if backend is not None and backend.name != "numpy":
        total, disp, turn = backend.substeps(batch, colors, lam, gravity_dv, target, h,
                                             config.substeps, config.iterations)
    else:
        total, disp, turn = _substeps(batch, colors, lam, gravity_dv, target, h,
                                      config.substeps, config.iterations)

    pos_fix = np.zeros((bodies.n, 3))
    rot_fix = np.zeros((bodies.n, 3))
    bounce = (vn_pre < -config.restitution_threshold) & (e > 0.0) & (total > 0.0)
    if np.any(bounce):
        goal = -e * vn_pre
        rest = np.zeros((m, 3))
        sub = [idx[bounce[idx]] for idx in colors]
        sub = [batch.part(idx) for idx in sub if idx.shape[0]]
        for _ in range(config.restitution_iterations):
            for part in sub:
                batch.sweep(part, rest, goal[part.rows], friction=False)
        total += rest[:, 0]
        # The sub-steps stopped the body on the surface; the bounce really began at the
        # time of impact t* = gap / approach speed, so let it travel for dt - t*.
        sel = np.nonzero(bounce)[0]
        t_hit = np.where(contacts.depth[sel] < 0.0,
                         np.clip(contacts.depth[sel] / vn_pre[sel], 0.0, dt), 0.0)
        impulse = n[sel] * (rest[sel, 0] * (dt - t_hit))[:, None]
        pos_fix, rot_fix = bodies.response(a[sel], b[sel], ra[sel], rb[sel], impulse)
    resist_rolling(bodies, colors, a, b, ra, rb, pair_coefficients(world, contacts.a, contacts.b),
                   total, config.rolling_iterations)

    normal_impulse = np.empty(m)
    normal_impulse[order] = total
    relative_velocity = np.empty((m, 3))
    relative_velocity[order] = v_pre
    motion = _free_motion(world, dt, config.substeps)
    motion.displacement[rows] = disp + pos_fix
    motion.rotation[rows] = turn + rot_fix
    motion.linear_velocity[rows] = bodies.v
    motion.angular_velocity[rows] = bodies.w
    result = SolveResult(normal_impulse, relative_velocity, motion.displacement,
                         motion.rotation, motion.linear_velocity, motion.angular_velocity)
    by_pair = np.argsort(pair, kind="stable")
    return result, SolverCache(pair[by_pair], anchor[by_pair], lam[by_pair], coloring)


@dataclass
class _Motion:
    displacement: np.ndarray
    rotation: np.ndarray
    linear_velocity: np.ndarray
    angular_velocity: np.ndarray


def _free_motion(world: World, dt: float, substeps: int) -> _Motion:
    """Every body's motion as if it touched nothing: the sub-step loop in closed form.

    ``substeps`` steps of ``v += g h; x += v h`` give ``v0 + S g h`` and
    ``h (S v0 + g h S (S + 1) / 2)``, so the loop itself only runs over the bodies in
    contact, which in a large world are few.
    """
    h = dt / substeps
    moving = ((world.kind == DYNAMIC) & world.awake)[:, None]
    v0, w0 = world.linear_velocity, world.angular_velocity
    g_h = np.where(moving, world.gravity * h, 0.0)
    return _Motion(h * (substeps * v0 + g_h * (substeps * (substeps + 1) / 2)), w0 * dt,
                   v0 + substeps * g_h, w0.copy())
