"""``placement: {mode: physics}``: objects dropped under gravity onto a support (the table, the
floor or an open box) and simulated with PyBullet until they rest.

One simulation per scene, in the process that samples the scene's first frame it renders
(:meth:`synth.sampling.frame.FrameSampler.scene` caches it for the scene's other frames). Its
result is a pure function of the scene's ``placement`` seed stream and the assets: every
simulation runs in a fresh headless (DIRECT) PyBullet client, with a fixed time step, fixed
solver iterations and Bullet's deterministic overlapping pairs, and every object is spawned,
stepped and read in a fixed order. So a scene rendered by two workers is simulated by both, to
the same bits, and a rerun repeats it exactly (on one machine: Bullet's float arithmetic is not
promised equal across CPUs).

Objects are spawned in a random order, at a random position (``pile: true``: all over one
spot), a uniform random rotation and a ``drop_height`` gap above what is there: into a box or
onto a pile one after the other, each above everything; spread on a table or floor all at once,
each above what lies under it. An object that leaves the support (falls off the
table, out of the box) or is still moving after ``physics.max_time`` simulated seconds is
dropped again, at most ``physics.redrops`` times, then removed; :class:`SimulationReport` (the
frames' ``placement`` meta) records both. A scene left without any object raises one
:class:`SynthError` line naming the scene.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from synth.assets import Asset
from synth.assets.collision import collision_shape, parts_obj, physical_properties
from synth.errors import SynthError
from synth.geometry import make_transform, random_rotation
from synth.sampling.placement import Placed
from synth.sampling.rng import uniform
from synth.spec.schema import Placement

GRAVITY = 9.81
CHECK_EVERY = 12                 # steps between rest checks
RELEASE_EVERY = 0.25             # simulated seconds between two releases
FLOOR_HALF = 50.0                # half size of the floor slab (m)
ROLLING = 0.002                  # rolling and spinning friction (m): cans on their side come to rest


@dataclass(frozen=True)
class Support:
    """What the objects fall onto, world z up. ``kind`` table: a ``table_xy`` top at z = 0 above a
    floor at ``floor_z``; floor: a floor at z = 0; container: an open box of ``container`` size
    standing at z = 0 (on the table when ``table_xy`` is set, else on the floor)."""

    kind: str
    table_xy: tuple[float, float] | None
    floor_z: float
    container: tuple[tuple[float, float, float], float] | None = None    # (outer size, wall thickness)
    reach: float = 1.0                                                     # floor: how far an object may roll

    def inner(self) -> tuple[np.ndarray, float, float]:
        """The container's inner half sizes (x, y), inner bottom z and rim z."""
        (sx, sy, sz), t = self.container
        return np.array([sx / 2 - t, sy / 2 - t]), t, sz

    def to_json(self) -> dict:
        d: dict = {"support": self.kind, "support_z": 0.0 if self.kind != "container" else self.inner()[1],
                   "floor_z": self.floor_z}
        if self.table_xy is not None:
            d["table_size"] = [float(v) for v in self.table_xy]
        if self.container is not None:
            d["container"] = {"size": [float(v) for v in self.container[0]], "wall_thickness": self.container[1]}
        return d


@dataclass
class SimulationReport:
    support: Support
    drops: dict[str, int] = field(default_factory=dict)        # name -> drops (1: landed first time)
    removed: dict[str, str] = field(default_factory=dict)      # name -> why
    settled: bool = True                                      # everything kept came to rest
    simulated_s: float = 0.0
    steps: int = 0

    def to_json(self) -> dict:
        return {"mode": "physics", **self.support.to_json(),
                "redropped": {k: v - 1 for k, v in self.drops.items() if v > 1},
                "removed": dict(self.removed), "settled": self.settled,
                "simulated_s": round(self.simulated_s, 6), "steps": self.steps}


def _pybullet():
    """pybullet, its import banner kept off stdout (the CLI's output may be machine-read)."""
    import sys
    if "pybullet" in sys.modules:
        return sys.modules["pybullet"]
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
            import pybullet
    finally:
        for fd, old in zip((1, 2), saved):
            os.dup2(old, fd)
            os.close(old)
    return pybullet


def container_boxes(support: Support) -> list[tuple[np.ndarray, np.ndarray]]:
    """The container's bottom and four walls as (centre, half sizes) boxes, world frame."""
    (sx, sy, sz), t = support.container
    return [(np.array([0.0, 0.0, t / 2]), np.array([sx / 2, sy / 2, t / 2])),
            (np.array([0.0, sy / 2 - t / 2, sz / 2]), np.array([sx / 2, t / 2, sz / 2])),
            (np.array([0.0, -sy / 2 + t / 2, sz / 2]), np.array([sx / 2, t / 2, sz / 2])),
            (np.array([sx / 2 - t / 2, 0.0, sz / 2]), np.array([t / 2, sy / 2 - t, sz / 2])),
            (np.array([-sx / 2 + t / 2, 0.0, sz / 2]), np.array([t / 2, sy / 2 - t, sz / 2]))]


class _Body:
    def __init__(self, asset: Asset, shape, props, radius: float):
        self.asset, self.shape, self.props, self.radius = asset, shape, props, radius
        self.id: int | None = None
        self.drops = 0


def simulate(assets: list[Asset], p: Placement, support: Support, rng: np.random.Generator,
             where: str) -> tuple[list[Placed], SimulationReport]:
    """Drop ``assets`` onto ``support`` and simulate until they rest: their resting poses (in
    the order of ``assets``, removed ones left out) and what happened."""
    pb = _pybullet()
    ph = p.physics
    report = SimulationReport(support)
    bodies = []
    for a in assets:
        shape = collision_shape(a.mesh_path).scaled(a.scale)
        props = physical_properties(a.info, shape.volume, f"{a.mesh_path.parent / 'model_info.json'}",
                                    ph.friction, ph.restitution)
        r = max(float(np.max(np.linalg.norm(v - shape.centre_of_mass, axis=1))) for v in shape.parts)
        bodies.append(_Body(a, shape, props, r))
    order = [bodies[i] for i in rng.permutation(len(bodies))]
    cid = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0, 0, -GRAVITY, physicsClientId=cid)
        pb.setPhysicsEngineParameter(fixedTimeStep=ph.time_step, numSolverIterations=ph.solver_iterations,
                                     numSubSteps=0, deterministicOverlappingPairs=1, physicsClientId=cid)
        _static(pb, cid, support, ph)
        shapes = {}
        pile_xy = np.zeros(2)
        steps_per_check = CHECK_EVERY
        t_sim, steps = 0.0, 0

        def step(n):
            nonlocal t_sim, steps
            for _ in range(n):
                pb.stepSimulation(physicsClientId=cid)
            steps += n
            t_sim += n * ph.time_step

        def top(xy=None, r=0.0) -> float:
            """The highest point of the bodies there (over the disc ``xy``, ``r``; None: anywhere)."""
            z = support.inner()[2] if support.kind == "container" else 0.0
            for b in bodies:
                if b.id is not None:
                    lo, hi = pb.getAABB(b.id, physicsClientId=cid)
                    if xy is None or (lo[0] - r <= xy[0] <= hi[0] + r and lo[1] - r <= xy[1] <= hi[1] + r):
                        z = max(z, hi[2])
            return z

        def spawn(b: _Body):
            b.drops += 1
            if p.pile:
                xy = pile_xy + rng.uniform(-0.25, 0.25, 2) * b.radius
            else:
                xy = _spawn_xy(support, p, b.radius, rng)
            z = (top() if in_turn else top(xy, b.radius)) + uniform(rng, p.drop_height) + b.radius
            R = random_rotation(rng)
            key = id(b)
            if key not in shapes:
                shapes[key] = _collision(pb, cid, b.shape)
            b.id = pb.createMultiBody(baseMass=b.props.mass, baseCollisionShapeIndex=shapes[key],
                                      basePosition=[float(xy[0]), float(xy[1]), float(z)],
                                      baseOrientation=_quat(R), physicsClientId=cid)
            pb.changeDynamics(b.id, -1, lateralFriction=b.props.friction, restitution=b.props.restitution,
                              rollingFriction=ROLLING, spinningFriction=ROLLING, physicsClientId=cid)

        def resting(b: _Body) -> bool:
            v, w = pb.getBaseVelocity(b.id, physicsClientId=cid)
            return float(np.linalg.norm(v)) + float(np.linalg.norm(w)) * b.radius < ph.rest_speed

        def run_until_rest(limit: float) -> bool:
            t_end, calm = t_sim + limit, 0
            while t_sim < t_end - 1e-9:
                step(steps_per_check)
                live = [b for b in bodies if b.id is not None]
                calm = calm + 1 if all(resting(b) for b in live) else 0
                if calm >= 3:
                    return True
            return False

        # piles and boxes: released in turn, each above everything (low impact speeds, no tunnelling
        # through walls); spread on a table or floor: all at once, each above what lies under it
        in_turn = p.pile or support.kind == "container"
        release = max(1, int(round(RELEASE_EVERY / ph.time_step))) if in_turn else 0
        for b in order:
            spawn(b)
            step(release)
        queue = list(order)
        while True:
            at_rest = run_until_rest(ph.max_time)
            bad = []
            for b in queue:
                if b.id is None:
                    continue
                why = _left(pb, cid, b, support)
                if why is None and not at_rest and not resting(b):
                    why = f"still moving after {ph.max_time:g} s"
                if why is not None:
                    bad.append((b, why))
            if not bad:
                report.settled = at_rest
                break
            for b, why in bad:
                pb.removeBody(b.id, physicsClientId=cid)
                b.id = None
                if b.drops > ph.redrops:
                    report.removed[b.asset.name] = why
                else:
                    spawn(b)
                    step(release)
        report.simulated_s, report.steps = t_sim, steps
        for b in bodies:
            if b.drops:
                report.drops[b.asset.name] = b.drops
        placed = []
        for b in bodies:
            if b.id is None:
                continue
            pos, q = pb.getBasePositionAndOrientation(b.id, physicsClientId=cid)
            R = np.asarray(pb.getMatrixFromQuaternion(q), float).reshape(3, 3)
            T_link = make_transform(R, np.asarray(pos, float))
            placed.append(Placed(b.asset, T_link @ make_transform(t=-b.shape.centre_of_mass)))
    finally:
        pb.disconnect(physicsClientId=cid)
    if not placed:
        why = "; ".join(f"{n}: {w}" for n, w in report.removed.items())
        raise SynthError(f"{where}: placement: no object could be settled on the {support.kind} after "
                         f"{ph.redrops + 1} drops each ({why})")
    return placed, report


def _quat(R: np.ndarray) -> list[float]:
    from scipy.spatial.transform import Rotation
    return [float(x) for x in Rotation.from_matrix(R).as_quat()]       # x, y, z, w like PyBullet


def _collision(pb, cid, shape) -> int:
    """The shape in a frame at its centre of mass (the body's frame)."""
    com = shape.centre_of_mass
    if shape.kind == "box":
        return pb.createCollisionShape(pb.GEOM_BOX, halfExtents=shape.half_extents.tolist(),
                                       collisionFramePosition=(shape.centre - com).tolist(), physicsClientId=cid)
    if shape.kind == "cylinder":
        h = float(np.sqrt(0.5))
        q = ([0.0, h, 0.0, h], [-h, 0.0, 0.0, h], [0.0, 0.0, 0.0, 1.0])[shape.axis]    # local z onto the axis
        return pb.createCollisionShape(pb.GEOM_CYLINDER, radius=float(shape.half_extents[0]),
                                       height=float(2 * shape.half_extents[1]),
                                       collisionFramePosition=(shape.centre - com).tolist(),
                                       collisionFrameOrientation=q, physicsClientId=cid)
    if shape.kind == "hull":
        return pb.createCollisionShape(pb.GEOM_MESH, vertices=(shape.parts[0] - com).tolist(), physicsClientId=cid)
    return pb.createCollisionShape(pb.GEOM_MESH, fileName=str(parts_obj(shape)),
                                   collisionFramePosition=(-com).tolist(), physicsClientId=cid)


def _static_box(pb, cid, centre, half, friction, restitution):
    cs = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[float(h) for h in half], physicsClientId=cid)
    body = pb.createMultiBody(baseMass=0, baseCollisionShapeIndex=cs, basePosition=[float(c) for c in centre],
                              physicsClientId=cid)
    pb.changeDynamics(body, -1, lateralFriction=friction, restitution=restitution, physicsClientId=cid)
    return body


def static_boxes(support: Support) -> list[tuple[np.ndarray, np.ndarray]]:
    """Floor, table top and container as (centre, half sizes) boxes, world frame (their tops where
    the renderer draws the surfaces)."""
    boxes = [(np.array([0.0, 0.0, support.floor_z - 0.05]), np.array([FLOOR_HALF, FLOOR_HALF, 0.05]))]
    if support.table_xy is not None:
        tx, ty = support.table_xy
        boxes.append((np.array([0.0, 0.0, -0.025]), np.array([tx / 2, ty / 2, 0.025])))
    if support.kind == "container":
        boxes += container_boxes(support)
    return boxes


def _static(pb, cid, support: Support, ph) -> None:
    for c, h in static_boxes(support):
        _static_box(pb, cid, c, h, ph.friction, ph.restitution)


def support_from_json(d: dict) -> Support:
    """The support a frame's ``placement`` meta describes (:meth:`SimulationReport.to_json`)."""
    c = d.get("container")
    return Support(str(d["support"]), tuple(d["table_size"]) if d.get("table_size") else None, float(d["floor_z"]),
                   (tuple(c["size"]), float(c["wall_thickness"])) if c else None)


def sinking(points_world: np.ndarray, support: Support) -> float:
    """How deep points lie inside the support's boxes (m; 0 when none does)."""
    worst = 0.0
    for c, h in static_boxes(support):
        d = h - np.abs(points_world - c)            # > 0 on every axis: inside
        inside = np.all(d > 0, axis=1)
        if inside.any():
            worst = max(worst, float(np.max(np.min(d[inside], axis=1))))
    return worst


def _spawn_xy(support: Support, p: Placement, radius: float, rng) -> np.ndarray:
    if support.kind == "container":
        half, _, _ = support.inner()
        lim = np.maximum(half - radius, 0.0)
        return rng.uniform(-1, 1, 2) * lim
    lim = p.spread
    if support.table_xy is not None:
        lim = min(lim, max(min(support.table_xy) / 2 - radius, 0.0))
    r, phi = lim * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
    return np.array([r * np.cos(phi), r * np.sin(phi)])


def _left(pb, cid, b: _Body, support: Support) -> str | None:
    """Why a body is not where it should rest (None: it is on its support)."""
    pos, _ = pb.getBasePositionAndOrientation(b.id, physicsClientId=cid)
    x, y, z = pos
    if support.kind == "container":
        half, _, _ = support.inner()
        if abs(x) > half[0] or abs(y) > half[1]:
            return "left the container"
        return None
    if support.kind == "table":
        tx, ty = support.table_xy
        if z < 0 or abs(x) > tx / 2 or abs(y) > ty / 2:
            return "fell off the table"
        return None
    if np.hypot(x, y) > support.reach:
        return f"rolled more than {support.reach:g} m away"
    return None


def check_physics(spec, name: str) -> None:
    """Refuse a physics placement its background cannot hold, before any scene is simulated."""
    p = spec.placement
    if p.mode != "physics":
        return
    if p.support == "table" and spec.background.table is None:
        raise SynthError(f"{name}: placement.support: 'table' needs a table (background.table is null); "
                         f"use support: floor or container")
    if p.support == "floor" and not spec.background.floor:
        raise SynthError(f"{name}: placement.support: 'floor' needs background.floor: true")
    if p.support == "container" and p.container.texture is not None:
        from pathlib import Path
        from synth.confinement import check_confined
        check_confined(Path(p.container.texture), f"{name}: placement.container.texture")
        if not Path(p.container.texture).is_file():
            raise SynthError(f"{name}: placement.container.texture: image not found: {p.container.texture}")


def physics_support(spec, table_xy) -> Support:
    """The scene's support: the table drawn for it, the floor, or the container (on either)."""
    p = spec.placement
    on_floor = p.support == "floor" or table_xy is None
    floor_z = 0.0 if on_floor else -spec.background.table.height
    container = (tuple(p.container.size), p.container.wall_thickness) if p.support == "container" else None
    return Support(p.support, None if p.support == "floor" else table_xy, floor_z, container,
                   reach=p.spread + 0.5)


def container_surfaces(support: Support, texture) -> tuple:
    """The container's boxes as textured rectangles, six faces each, for every renderer."""
    from pathlib import Path
    from synth.scene import Material, Surface
    out = []
    tex = Path(texture) if texture is not None else None
    mat = Material(roughness=0.8, specular=0.1)
    for bi, (c, h) in enumerate(container_boxes(support)):
        for k in range(3):
            for sgn in (1.0, -1.0):
                n = np.zeros(3)
                n[k] = sgn
                u = np.zeros(3)
                u[(k + 1) % 3] = 1.0
                v = np.cross(n, u)
                R = np.stack([u, v, n], axis=1)
                size = (2 * h[(k + 1) % 3], 2 * h[(k + 2) % 3])
                out.append(Surface(f"container_{bi}_{'xyz'[k]}{'+' if sgn > 0 else '-'}",
                                   make_transform(R, c + n * h[k]), size, tex, tile_m=0.3, material=mat))
    return tuple(out)
