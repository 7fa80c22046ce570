"""Rigid-body benchmark: dve.sim against PyBullet and MuJoCo on the same settled piles.

Scenes: spheres (radius 0.5 m) and boxes dropped into a walled box, dt = 1/240 s. The pile
is built on a lattice with horizontal jitter (so it really piles), settled once in dve
(with a coarse 60 Hz step and sleeping on, which only makes settling cheap), and the *same*
settled poses are loaded into every engine at rest. Each engine then runs a short untimed
warm-up at 240 Hz and 50 timed steps; we report the median ms per step, touching contacts
per step, the deepest penetration and the relative energy drift over the timed steps.
Sleeping is disabled everywhere while timing, so nobody wins by not simulating. Peers use their
best setting for resting piles: PyBullet's default sequential-impulse solver, MuJoCo's CG
solver (the default Newton solver is far slower on piles).

    python bench/bench_physics.py [--quick] [--json out.json] [--scenes spheres_1000 ...]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import partial

import numpy as np

from dve.sim import BodyKind, StepConfig, World, step
from dve.sim import quat as q
from dve.sim.physics import shapes
from dve.sim.physics.backend import choose_backend
from dve.sim.physics.shapes import ShapeType
from dve.sim.physics.sleep import SleepConfig
from dve.sim.physics.solver import SolverConfig

DT = 1.0 / 240.0
G = 9.81
RADIUS = 0.5
BOX_HALF = 0.4
WALL = 0.5  # wall half thickness
DENSITY = 1000.0
FRICTION = 0.5
DVE_CONFIG = StepConfig(solver=SolverConfig(substeps=2, iterations=3),
                        sleep=SleepConfig(enabled=False))
SETTLE_DT = 1.0 / 60.0
SETTLE_CONFIG = StepConfig(solver=SolverConfig(substeps=4, iterations=2))


@dataclass
class Scene:
    """A pile: body shape, count and the walled box that holds it."""

    name: str
    shape: str  # "sphere" or "box"
    count: int

    @property
    def side(self) -> float:
        """Inner width of the walled box: about ten layers of bodies."""
        return float(np.sqrt(self.count / 10.0)) + 1.0

    @property
    def wall_height(self) -> float:
        return 14.0


def walls(scene: Scene) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    """(centre, half extents) of the four static walls."""
    s, h, t = scene.side / 2.0, scene.wall_height / 2.0, WALL
    return [((s + t, 0.0, h), (t, s + 2 * t, h)), ((-s - t, 0.0, h), (t, s + 2 * t, h)),
            ((0.0, s + t, h), (s, t, h)), ((0.0, -s - t, h), (s, t, h))]


def lattice(scene: Scene, seed: int = 0) -> np.ndarray:
    """Start positions: a loose lattice with +-10 cm horizontal jitter."""
    rng = np.random.default_rng(seed)
    per_row = int(np.floor(scene.side - 0.2))
    layers = -(-scene.count // per_row**2)
    g = np.stack(np.meshgrid(np.arange(per_row), np.arange(per_row), np.arange(layers),
                             indexing="ij"), -1).reshape(-1, 3)[: scene.count].astype(float)
    pos = np.empty((scene.count, 3))
    span = scene.side - 2 * RADIUS - 0.25
    pos[:, :2] = (g[:, :2] / max(per_row - 1, 1) - 0.5) * span
    pos[:, :2] += rng.uniform(-0.1, 0.1, (scene.count, 2))
    pos[:, 2] = RADIUS + 0.05 + g[:, 2] * 1.1
    return pos


# ------------------------------------------------------------------ dve
def dve_world(scene: Scene, pos: np.ndarray, quat: np.ndarray) -> World:
    w = World(capacity=scene.count + 8)
    w.add_body(shapes.plane(), kind=BodyKind.STATIC, friction=FRICTION)
    for centre, half in walls(scene):
        w.add_body(shapes.box(half), centre, kind=BodyKind.STATIC, friction=FRICTION)
    n = scene.count
    kind = ShapeType.SPHERE if scene.shape == "sphere" else ShapeType.BOX
    dims = np.tile([RADIUS, 0, 0] if scene.shape == "sphere" else [BOX_HALF] * 3, (n, 1))
    w.add_bodies(np.full(n, kind), dims, pos, quat, density=DENSITY, friction=FRICTION)
    return w


def settle(scene: Scene, seconds: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Drop the lattice in dve and return the settled poses and the wall time it took.

    Settling only has to produce a resting pile, so it runs at 60 Hz with sleeping on
    (bodies at rest drop out of the solve); the timed runs use 240 Hz without sleeping.
    """
    pos = lattice(scene)
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (scene.count, 1))
    w = dve_world(scene, pos, quat)
    start = time.perf_counter()
    steps = round(seconds / SETTLE_DT)
    for k in range(steps):
        step(w, SETTLE_DT, SETTLE_CONFIG)
        if (k + 1) % 30 == 0 or k + 1 == steps:
            awake = int(np.count_nonzero(w.awake & (w.kind == BodyKind.DYNAMIC)))
            print(f"  settling {scene.name}: {(k + 1) * SETTLE_DT:.1f}/{seconds:.1f} s, "
                  f"{awake} awake, {time.perf_counter() - start:.0f} s wall", file=sys.stderr,
                  flush=True)
    dyn = w.kind == BodyKind.DYNAMIC
    return w.position[dyn].copy(), w.orientation[dyn].copy(), time.perf_counter() - start


@dataclass
class Run:
    ms: float
    contacts: float
    penetration: float
    energy_drift: float


def energy(mass: np.ndarray, inertia: np.ndarray, z: np.ndarray, v: np.ndarray,
           w_body: np.ndarray) -> float:
    """Kinetic + potential energy; ``w_body`` is angular velocity in the body frame."""
    return float(0.5 * (mass * (v * v).sum(1)).sum() + 0.5 * (inertia * w_body**2).sum()
                 + (mass * G * z).sum())


def timed(steps: int, warmup: int, advance: Callable[[], None],
          touching: Callable[[], tuple[int, float]], total_energy: Callable[[], float]) -> Run:
    """Warm up, then time ``steps`` steps.

    ``touching`` -> (touching contacts, deepest penetration) after every step; the energy
    is read only before and after the timed steps (it costs a full state read-out).
    """
    for _ in range(warmup):
        advance()
    times, contacts, pen = [], [], 0.0
    e0 = total_energy()
    for _ in range(steps):
        t = time.perf_counter()
        advance()
        times.append((time.perf_counter() - t) * 1e3)
        c, p = touching()
        contacts.append(c)
        pen = max(pen, p)
    e1 = total_energy()
    return Run(statistics.median(times), float(np.mean(contacts)), pen,
               (e1 - e0) / abs(e0) if e0 else 0.0)


def run_dve(scene: Scene, pos: np.ndarray, quat: np.ndarray, steps: int, warmup: int,
            config: StepConfig = DVE_CONFIG) -> Run:
    w = dve_world(scene, pos, quat)
    dyn = np.nonzero(w.kind == BodyKind.DYNAMIC)[0]
    last: dict[str, object] = {}

    def advance() -> None:
        last["r"] = step(w, DT, config)

    def touching() -> tuple[int, float]:
        r = last.get("r")
        if r is None or not len(r.contacts):  # type: ignore[attr-defined]
            return 0, 0.0
        return (r.active_contacts,  # type: ignore[attr-defined]
                float(max(r.contacts.depth.max(), 0.0)))  # type: ignore[attr-defined]

    def total_energy() -> float:
        w_body = q.rotate(q.conjugate(w.orientation[dyn]), w.angular_velocity[dyn])
        return energy(w.mass[dyn], w.inertia[dyn], w.position[dyn, 2], w.linear_velocity[dyn],
                      w_body)

    return timed(steps, warmup, advance, touching, total_energy)


# ------------------------------------------------------------------ PyBullet
def run_pybullet(scene: Scene, pos: np.ndarray, quat: np.ndarray, steps: int,
                 warmup: int) -> Run:
    import pybullet as p

    cid = p.connect(p.DIRECT)
    try:
        p.setGravity(0, 0, -G, physicsClientId=cid)
        p.setPhysicsEngineParameter(fixedTimeStep=DT, physicsClientId=cid)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        p.changeDynamics(p.createMultiBody(0, plane, physicsClientId=cid), -1,
                         lateralFriction=FRICTION, physicsClientId=cid)
        for centre, half in walls(scene):
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
            body = p.createMultiBody(0, shape, basePosition=centre, physicsClientId=cid)
            p.changeDynamics(body, -1, lateralFriction=FRICTION, physicsClientId=cid)
        if scene.shape == "sphere":
            shape = p.createCollisionShape(p.GEOM_SPHERE, radius=RADIUS, physicsClientId=cid)
            mass = DENSITY * 4.0 / 3.0 * np.pi * RADIUS**3
            inertia = np.full(3, 0.4 * mass * RADIUS**2)
        else:
            shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=[BOX_HALF] * 3,
                                           physicsClientId=cid)
            mass = DENSITY * (2 * BOX_HALF) ** 3
            inertia = np.full(3, mass * (2 * BOX_HALF) ** 2 / 6.0)
        ids = []
        for x, qq in zip(pos, quat, strict=True):
            b = p.createMultiBody(mass, shape, basePosition=x.tolist(),
                                  baseOrientation=qq.tolist(), physicsClientId=cid)
            p.changeDynamics(b, -1, lateralFriction=FRICTION, restitution=0.0,
                             activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING,
                             physicsClientId=cid)
            ids.append(b)
        masses = np.full(len(ids), mass)
        inertias = np.tile(inertia, (len(ids), 1))

        def touching() -> tuple[int, float]:
            dist = [c[8] for c in p.getContactPoints(physicsClientId=cid) if c[8] <= 0.0]
            return len(dist), -min(dist, default=0.0)

        def total_energy() -> float:
            state = [p.getBasePositionAndOrientation(b, physicsClientId=cid)
                     + p.getBaseVelocity(b, physicsClientId=cid) for b in ids]
            xyz, orn, lin, ang = (np.array([s[k] for s in state]) for k in range(4))
            w_body = q.rotate(q.conjugate(orn), ang)
            return energy(masses, inertias, xyz[:, 2], lin, w_body)

        return timed(steps, warmup, lambda: p.stepSimulation(physicsClientId=cid), touching,
                     total_energy)
    finally:
        p.disconnect(cid)


# ------------------------------------------------------------------ MuJoCo
def run_mujoco(scene: Scene, pos: np.ndarray, quat: np.ndarray, steps: int,
               warmup: int) -> Run:
    import mujoco

    geom = (f'type="sphere" size="{RADIUS}"' if scene.shape == "sphere"
            else f'type="box" size="{BOX_HALF} {BOX_HALF} {BOX_HALF}"')
    fr = f'friction="{FRICTION} 0.005 0.0001"'
    wall_xml = "".join(f'<geom type="box" pos="{c[0]} {c[1]} {c[2]}" '
                       f'size="{h[0]} {h[1]} {h[2]}" {fr}/>' for c, h in walls(scene))
    bodies = "".join(f'<body pos="{x[0]} {x[1]} {x[2]}"><freejoint/>'
                     f'<geom {geom} density="{DENSITY}" {fr}/></body>' for x in pos)
    xml = (f'<mujoco><option timestep="{DT}" solver="CG" gravity="0 0 {-G}"/>'
           f'<size memory="{max(64, scene.count // 10)}M"/>'
           f'<worldbody><geom type="plane" size="0 0 1" {fr}/>{wall_xml}{bodies}'
           f'</worldbody></mujoco>')
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    qpos = data.qpos.reshape(-1, 7)
    qpos[:, :3] = pos
    qpos[:, 3] = quat[:, 3]
    qpos[:, 4:] = quat[:, :3]
    mujoco.mj_forward(model, data)
    mass = model.body_mass[1:]
    inertia = model.body_inertia[1:]

    def touching() -> tuple[int, float]:
        dist = data.contact.dist[:data.ncon]
        return int(np.count_nonzero(dist <= 0.0)), float(max(-dist.min(initial=0.0), 0.0))

    def total_energy() -> float:
        qv = data.qvel.reshape(-1, 6)
        return energy(mass, inertia, data.qpos.reshape(-1, 7)[:, 2], qv[:, :3], qv[:, 3:])

    return timed(steps, warmup, lambda: mujoco.mj_step(model, data), touching, total_energy)


# ------------------------------------------------------------------ main
PEERS: dict[str, Callable[..., Run]] = {"pybullet": run_pybullet, "mujoco": run_mujoco}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small piles, a few seconds")
    ap.add_argument("--json", metavar="PATH", help="write the results as JSON")
    ap.add_argument("--scenes", nargs="*", help="subset of scene names")
    ap.add_argument("--no-peers", action="store_true", help="time dve only")
    ap.add_argument("--backend", choices=("numpy", "opencl", "auto"), default="numpy",
                    help="dve's physics backend, resolved per scene as `dve server` does "
                         "(auto: the faster on a few steps; opencl: numpy where none runs)")
    args = ap.parse_args(argv)
    if args.quick:
        scenes = [Scene("spheres_200", "sphere", 200), Scene("boxes_100", "box", 100)]
        settle_s, steps, warmup = 0.5, 20, 5
    else:
        scenes = [Scene("spheres_1000", "sphere", 1000), Scene("spheres_10000", "sphere", 10000),
                  Scene("boxes_1000", "box", 1000)]
        settle_s, steps, warmup = 3.0, 50, 20
    if args.scenes:
        scenes = [s for s in scenes if s.name in args.scenes]
    metrics: dict[str, float] = {}
    backends: dict[str, dict[str, object]] = {}
    targets: dict[str, dict[str, float | str]] = {}
    print(f"{'scene':<15}{'engine':<10}{'ms/step':>10}{'contacts':>10}{'max pen mm':>12}"
          f"{'E drift':>10}{'dve/peer':>10}")
    for scene in scenes:
        pos, quat, settle_wall = settle(scene, settle_s)
        metrics[f"{scene.name}.settle_wall_s"] = round(settle_wall, 2)
        choice = choose_backend(args.backend, dve_world(scene, pos, quat), DT,
                                time.perf_counter, config=DVE_CONFIG)
        backends[scene.name] = asdict(choice)
        print(f"  {scene.name}: physics backend {choice.name} (asked {choice.requested}"
              + "".join(f", {n} {ms:.1f} ms/step" for n, ms in choice.step_ms.items())
              + (f"; fallback: {choice.fallback}" if choice.fallback else "") + ")",
              file=sys.stderr, flush=True)
        dve = partial(run_dve, config=replace(DVE_CONFIG, backend=choice.name))
        engines = {"dve": dve} | ({} if args.no_peers else PEERS)
        results = {}
        for name, fn in engines.items():
            began = time.perf_counter()
            try:
                results[name] = fn(scene, pos, quat, steps, warmup)
            except ImportError as exc:
                print(f"  {name} unavailable: {exc}", file=sys.stderr)
                continue
            print(f"  {scene.name} in {name}: {results[name].ms:.1f} ms/step "
                  f"({time.perf_counter() - began:.0f} s wall incl. setup)", file=sys.stderr,
                  flush=True)
        ours = results["dve"].ms
        for engine, r in results.items():
            ratio = ours / r.ms if engine != "dve" else 1.0
            print(f"{scene.name:<15}{engine:<10}{r.ms:>10.2f}{r.contacts:>10.0f}"
                  f"{r.penetration * 1e3:>12.2f}{r.energy_drift:>10.2e}{ratio:>10.2f}")
            pre = f"{scene.name}.{engine}"
            metrics[f"{pre}.ms_per_step"] = round(r.ms, 3)
            metrics[f"{pre}.contacts_per_step"] = round(r.contacts, 1)
            metrics[f"{pre}.max_penetration_m"] = round(r.penetration, 5)
            metrics[f"{pre}.energy_drift"] = float(f"{r.energy_drift:.3e}")
            if engine != "dve":
                metrics[f"{scene.name}.ratio_to_{engine}"] = round(ratio, 3)
                if scene.shape == "sphere":
                    targets[f"{scene.name}.ratio_to_{engine}"] = {
                        "value": round(ratio, 3), "op": "<=", "target": 1.0}
        if scene.shape == "sphere":
            targets[f"{scene.name}.dve.max_penetration_m"] = {
                "value": metrics[f"{scene.name}.dve.max_penetration_m"], "op": "<=",
                "target": 0.01}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"benchmark": "physics", "backend": backends, "metrics": metrics,
                       "targets": targets}, fh, indent=2)
    return 0


if __name__ == "__main__":
    sys.exit(main())
