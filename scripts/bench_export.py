"""Benchmark of `synth export bop` / `synth export coco` on a generated dataset.

    synth generate scene_specs/dttd_synthetic.yaml --out out/dttd1000 --frames 1000
    python scripts/bench_export.py out/dttd1000 --work out/bench_export [--keep-distortion] [--coco] [--workers N]

Prints the wall and CPU time (the process's own; on a shared machine wall time includes waiting
for the cores), the per-stage split, and the size of the export (and of the source).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import time
from pathlib import Path

from synth.dataset.bop import export_bop
from synth.dataset.coco import export_coco


def size(p: Path) -> int:
    return sum(f.stat().st_size for f in p.rglob("*") if f.is_file()) if p.is_dir() else p.stat().st_size


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("src")
    ap.add_argument("--work", required=True)
    ap.add_argument("--keep-distortion", action="store_true")
    ap.add_argument("--coco", action="store_true", help="also time export coco")
    ap.add_argument("--frames", type=int)
    ap.add_argument("--workers", type=int, default=1)
    a = ap.parse_args()
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    out = work / ("bop_keep" if a.keep_distortion else "bop")
    shutil.rmtree(out, ignore_errors=True)
    res = {"workers": a.workers, "machine": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d")}
    c0 = time.process_time()
    s = export_bop(a.src, out, keep_distortion=a.keep_distortion, frames=a.frames, workers=a.workers)
    cpu = time.process_time() - c0
    res["bop"] = {"images": s.images, "instances": s.instances, "seconds": round(s.seconds, 1),
                  "cpu_seconds": round(cpu, 1), "ms_per_image": round(1000 * s.seconds / s.images, 1), "bytes": s.bytes,
                  "source_bytes": size(Path(a.src)), "amodal_rendered": s.rendered_amodal,
                  "undistorted": s.undistorted,
                  "stage_ms_per_image": {k: round(1000 * v / s.images, 1) for k, v in s.stage_s.items()}}
    if a.coco:
        c0 = time.process_time()
        c = export_coco(a.src, work / "coco.json", frames=a.frames)
        res["coco"] = {"images": c.images, "annotations": c.annotations, "seconds": round(c.seconds, 1),
                       "cpu_seconds": round(time.process_time() - c0, 1),
                       "bytes": size(c.out)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
