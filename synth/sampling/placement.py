"""Object placement: ``free`` (DTTD's synthesizer done right) and ``tabletop`` (resting poses).

Both are collision-free by construction: every pair of objects is tested with an exact
separating-axis test on their oriented bounding boxes (conservative: boxes never intersect,
so neither do the models inside them).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from synth.assets import Asset, AssetLibrary
from synth.errors import SynthError
from synth.geometry import axis_angle, make_transform, obb_overlap, random_rotation, rotation_about_axes
from synth.sampling.rng import integer
from synth.spec.schema import Placement, Spec


@dataclass(frozen=True)
class Placed:
    asset: Asset
    T_world_obj: np.ndarray


def _box(asset: Asset, T: np.ndarray):
    lo, hi = asset.bounds
    return T[:3, :3] @ ((lo + hi) / 2) + T[:3, 3], T[:3, :3], (hi - lo) / 2


def asset_scales(groups) -> dict[int, float]:
    return {a.id: a.scale for pool, _ in groups for a in pool}


def collides(a: Asset, Ta: np.ndarray, b: Asset, Tb: np.ndarray, gap: float) -> bool:
    return obb_overlap(*_box(a, Ta), *_box(b, Tb), margin=gap)


def resolve_groups(spec: Spec, lib: AssetLibrary, name: str) -> list[tuple[list[Asset], tuple[int, int]]]:
    """Each object group's candidate assets (scaled) and count range, checked against the library."""
    groups = []
    scales: dict[int, float] = {}
    for gi, g in enumerate(spec.objects):
        if g.assets == "all":
            pool = list(lib)
        else:
            pool = [lib.resolve(ref, f"{name}: objects[{gi}].assets[{j}]") for j, ref in enumerate(g.assets)]
            first: dict[int, int] = {}
            for j, a in enumerate(pool):
                if a.id in first:
                    raise SynthError(f"{name}: objects[{gi}].assets[{j}]: '{a.name}' is already assets[{first[a.id]}] "
                                     f"of this group (the DTTD layout keys poses by object id, so an object appears "
                                     f"once per frame)")
                first[a.id] = j
        pool = [lib.with_scale(a, g.scale) for a in pool]
        for a in pool:
            if scales.setdefault(a.id, g.scale) != g.scale:
                raise SynthError(f"{name}: objects[{gi}].scale: asset '{a.name}' already has scale "
                                 f"{scales[a.id]} in another group (one model per object id)")
        if g.count[1] > len(pool):
            raise SynthError(f"{name}: objects[{gi}].count: at most {len(pool)} distinct assets are available "
                             f"(the DTTD layout keys poses by object id, so an object appears once per frame)")
        # Earlier groups draw first and may take this group's assets: its count must still be met.
        ids = {a.id for a in pool}
        taken = sum(min(c[1], len(ids & {a.id for a in p})) for p, c in groups)
        if taken and g.count[1] > len(pool) - taken:
            raise SynthError(f"{name}: objects[{gi}].count: earlier groups may take {taken} of this group's "
                             f"{len(pool)} assets, leaving {max(len(pool) - taken, 0)} for a count of up to "
                             f"{g.count[1]} (an object appears once per frame; make the groups disjoint)")
        groups.append((pool, g.count))
    return groups


def reflectivity_overrides(spec: Spec, groups, name: str) -> dict[int, tuple[float, float]]:
    """Asset id -> the 850 nm reflectivity range its object group sets (one value per object id)."""
    out: dict[int, tuple[float, float]] = {}
    for gi, (g, (pool, _)) in enumerate(zip(spec.objects, groups)):
        if g.reflectivity_ir is None:
            continue
        for a in pool:
            if out.setdefault(a.id, tuple(g.reflectivity_ir)) != tuple(g.reflectivity_ir):
                raise SynthError(f"{name}: objects[{gi}].reflectivity_ir: asset '{a.name}' already has "
                                 f"{list(out[a.id])} in another group (one material per object id)")
    return out


def choose_assets(groups, rng: np.random.Generator, total: int | None = None) -> list[Asset]:
    """Distinct assets: ``count`` from each group (or ``total`` overall, taken in group order)."""
    chosen: list[Asset] = []
    for pool, count in groups:
        free = [a for a in pool if all(a.id != c.id for c in chosen)]
        n = min(integer(rng, count), len(free))
        idx = rng.permutation(len(free))[:n]
        chosen.extend(free[i] for i in sorted(idx))
    if total is not None:
        chosen = chosen[:max(1, total)]
    return chosen


def check_room(spec: Spec, groups: list[tuple[list[Asset], tuple[int, int]]], name: str) -> None:
    """Refuse a tabletop assortment that cannot fit, before any scene spends ``max_tries`` per object
    on it. Each object's footprint holds a disc of half its smallest extent around its box centre;
    the centres lie within ``spread`` of the table centre (plus the largest offset of a box centre
    from its model origin), so the discs of the fewest objects a scene places must fit, area for
    area, in the disc of radius spread + largest disc radius + offset - and on the largest table."""
    p = spec.placement
    if p.mode != "tabletop":
        return
    discs, reach = [], 0.0
    for pool, (lo, _hi) in groups:
        r = sorted(0.5 * float(np.min(a.extents)) for a in pool)
        discs += r[:lo]
        reach = max([reach] + [0.5 * float(np.min(a.extents)) + float(np.linalg.norm(
            (a.bounds[0] + a.bounds[1])[:2] / 2)) for a in pool])
    need = float(np.pi * np.sum(np.square(discs)))
    room = np.pi * (p.spread + reach) ** 2
    table = spec.background.table
    if table is not None:
        room = min(room, max(table.size_x[1] - 0.04, 0.0) * max(table.size_y[1] - 0.04, 0.0))
    if len(discs) > 1 and need > room:
        raise SynthError(f"{name}: placement.spread: {len(discs)} objects need at least {need:.3g} m^2 of table; "
                         f"a spread of {p.spread:g} m holds {room:.3g} m^2 (widen placement.spread or the table, "
                         f"or place fewer objects)")


def _rotation(p: Placement, rng) -> np.ndarray:
    return random_rotation(rng) if p.rotation == "uniform" else rotation_about_axes(rng, p.rotation.axes)


def place_free(assets: list[Asset], p: Placement, T_world_ref: np.ndarray, kind: str,
               rng: np.random.Generator) -> list[Placed]:
    """Random movement and rotation in a volume in front of the reference camera.

    ``kind``: 'single' (one object), 'apart' (uniform positions, kept ``apart_gap`` apart) or
    'cluttered' (started near one point and pushed apart until they no longer collide).
    """
    centre, half = np.asarray(p.volume.center), np.asarray(p.volume.extent)
    if kind == "single":
        assets = assets[:1]
    placed: list[tuple[Asset, np.ndarray]] = []
    gap = p.apart_gap if kind == "apart" else p.min_gap
    for a in assets:
        for _ in range(p.max_tries):
            R = _rotation(p, rng)
            if kind == "cluttered":
                t = centre + rng.uniform(-1, 1, 3) * np.minimum(half, 0.06)
            else:
                t = centre + rng.uniform(-1, 1, 3) * half
            T = make_transform(R, t)
            if kind == "cluttered":
                T = _push_out(a, T, placed, gap, centre, half)
                if T is None:
                    continue
            if not any(collides(a, T, b, Tb, gap) for b, Tb in placed):
                placed.append((a, T))
                break
    return [Placed(a, T_world_ref @ T) for a, T in placed]


def _push_out(a, T, placed, gap, centre, half, step=0.01, iters=60):
    """Move ``a`` away from the objects it collides with until it is free (or give up)."""
    T = T.copy()
    for _ in range(iters):
        hits = [Tb for b, Tb in placed if collides(a, T, b, Tb, gap)]
        if not hits:
            return T
        away = sum(T[:3, 3] - Tb[:3, 3] for Tb in hits)
        n = np.linalg.norm(away)
        away = away / n if n > 1e-9 else np.array([1.0, 0.0, 0.0])
        T[:3, 3] = np.clip(T[:3, 3] + away * step, centre - half, centre + half)
    return None


def place_tabletop(assets: list[Asset], p: Placement, table_xy: tuple[float, float],
                   rng: np.random.Generator) -> list[Placed]:
    """A static assortment resting in stable poses on a support plane at world z = 0."""
    placed: list[Placed] = []
    lim = np.array(table_xy) / 2
    for a in assets:
        # no resting poses (a degenerate hull): the model as it is, its lowest point on the table
        poses = a.stable_poses() or [(make_transform(t=[0.0, 0.0, -float(a.bounds[0][2])]), 1.0)]
        probs = np.array([q for _, q in poses])
        for _ in range(p.max_tries):
            T_rest = poses[rng.choice(len(poses), p=probs / probs.sum())][0]
            r, phi = p.spread * np.sqrt(rng.random()), rng.uniform(0, 2 * np.pi)
            xy = np.array([r * np.cos(phi), r * np.sin(phi)])
            T = make_transform(axis_angle((0, 0, 1), rng.uniform(0, 2 * np.pi)), [*xy, 0.0]) @ T_rest
            c, R, h = _box(a, T)
            reach = np.abs(R) @ h
            if np.any(np.abs(c[:2]) + reach[:2] > lim - 0.02):
                continue  # keep it on the table
            if not any(collides(a, T, b.asset, b.T_world_obj, p.min_gap) for b in placed):
                placed.append(Placed(a, T))
                break
    return placed
