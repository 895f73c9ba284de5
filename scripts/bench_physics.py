"""Simulation cost per scene of ``placement: {mode: physics}`` (PyBullet, one process).

    python scripts/bench_physics.py --scenes 10

Per case: wall seconds per scene of ``FrameSampler.scene`` (the simulation and the scene's
other draws; collision shapes already cached), simulated seconds and steps, re-drops and
removals, and the deepest interpenetration of two models at the resting poses (mm).
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from synth.assets.collision import penetration_depth, solid
from synth.pipeline import load_library
from synth.sampling.frame import FrameSampler
from synth.spec.schema import Spec

CASES = {
    "table, 3-5 objects (DTTD-style)": ({"support": "table", "spread": 0.3}, (3, 5)),
    "table, pile of 10": ({"support": "table", "pile": True}, (10, 10)),
    "bin 0.5x0.4x0.2, 10 objects": ({"support": "container"}, (10, 10)),
    "floor, 10 objects": ({"support": "floor"}, (10, 10)),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=10)
    args = ap.parse_args()
    for label, (placement, count) in CASES.items():
        spec = Spec.model_validate({"objects": [{"assets": "all", "count": list(count)}],
                                    "placement": {"mode": "physics", **placement}})
        s = FrameSampler(spec, load_library(spec, "bench"), "bench")
        s.scene(10_000)                                    # shapes cached, imports done
        wall, sim, steps, redrops, removed, pen = [], [], [], 0, 0, 0.0
        solids = {}
        for i in range(args.scenes):
            t = time.perf_counter()
            setup = s.scene(i)
            wall.append(time.perf_counter() - t)
            r = setup.simulation
            sim.append(r.simulated_s)
            steps.append(r.steps)
            redrops += sum(v - 1 for v in r.drops.values())
            removed += len(r.removed)
            for p in setup.placed:
                solids.setdefault(p.asset.name, (solid(p.asset.mesh_path, p.asset.scale), p.asset.points()[::5]))
            for a, b in itertools.combinations(setup.placed, 2):
                (ma, pa), (mb, pb) = solids[a.asset.name], solids[b.asset.name]
                pen = max(pen, penetration_depth(ma, a.T_world_obj, pa, mb, b.T_world_obj, pb))
        print(f"{label:34s} {np.mean(wall):6.2f} s/scene (median {np.median(wall):.2f}, max {max(wall):.2f}), "
              f"simulated {np.mean(sim):.2f} s, {np.mean(steps):.0f} steps ({1e3 * sum(wall) / sum(steps):.2f} ms "
              f"each), re-drops {redrops}, removed {removed}, max interpenetration {pen * 1000:.2f} mm")


if __name__ == "__main__":
    main()
