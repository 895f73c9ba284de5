#!/usr/bin/env python
"""The README's backend picture: the same FrameScene through the raster backend and through
Blender/Cycles, side by side, with the label map of each underneath.

    .venv/bin/python scripts/make_backend_comparison.py [--spec scene_specs/demo.yaml]
        [--scene 2 --frame 0] [--samples 4] [--out assets/readme/backends.png]

Renders at the spec camera's aspect with a 1280x720 pinhole camera (the default Blender
preset unless --samples is given), then scales each panel to --width pixels.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from synth.assets import AssetLibrary  # noqa: E402
from synth.render.base import create_renderer  # noqa: E402
from synth.sampling.frame import FrameSampler  # noqa: E402
from synth.spec.load import load_spec, parse_spec  # noqa: E402


def colour_ids(ids: np.ndarray) -> np.ndarray:
    rng = np.random.default_rng(3)
    lut = rng.integers(60, 255, (65536, 3), dtype=np.uint8)
    lut[0] = 0
    return lut[ids]


def label(img: np.ndarray, text: str) -> np.ndarray:
    import cv2
    out = img.copy()
    cv2.putText(out, text, (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (0, 0, 0), 4, cv2.LINE_AA)
    cv2.putText(out, text, (12, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8, (255, 255, 255), 2, cv2.LINE_AA)
    return out


def main():
    import cv2
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--spec", default=str(ROOT / "scene_specs" / "demo.yaml"))
    ap.add_argument("--scene", type=int, default=2)
    ap.add_argument("--frame", type=int, default=0)
    ap.add_argument("--samples", type=int, default=None, help="Cycles samples (default: the spec's preset)")
    ap.add_argument("--width", type=int, default=640, help="width of each panel in the PNG")
    ap.add_argument("--out", default=str(ROOT / "assets" / "readme" / "backends.png"))
    args = ap.parse_args()

    data = load_spec(args.spec).model_dump(mode="json")
    data["camera"]["resolution"] = [1280, 720]
    if args.samples is not None:
        data["render"]["blender"]["samples"] = args.samples
    spec = parse_spec(data, Path(args.spec).name)
    sampler = FrameSampler(spec, AssetLibrary.load(), Path(args.spec).stem)
    scene = sampler.frame(args.scene, args.frame)
    c = sampler.camera
    cam = type(c)(c.width, c.height, c.fx, c.fy, c.cx, c.cy)       # the same camera without distortion
    kw = dict(settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)
    a = create_renderer("raster", **kw).render(scene, cam)
    blender = create_renderer("blender", **kw)
    t = time.perf_counter()
    b = blender.render(scene, cam)
    _ = b.rgb                                     # the beauty render runs on first access
    dt = time.perf_counter() - t
    blender.close()

    h = round(cam.height * args.width / cam.width)

    def fit(img, interp):
        return cv2.resize(img, (args.width, h), interpolation=interp)

    top = np.hstack([label(fit(a.rgb, cv2.INTER_AREA), "raster (moderngl)"),
                     label(fit(b.rgb, cv2.INTER_AREA),
                           f"blender (Cycles, {spec.render.blender.samples} spp + OIDN)")])
    bottom = np.hstack([label(fit(colour_ids(a.ids), cv2.INTER_NEAREST), "raster labels"),
                        label(fit(colour_ids(b.ids), cv2.INTER_NEAREST), "blender labels (object index pass)")])
    img = np.vstack([top, bottom])
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), img[:, :, ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
    agree = [float(((a.ids == o.instance_id) & (b.ids == o.instance_id)).sum()
                   / max(((a.ids == o.instance_id) | (b.ids == o.instance_id)).sum(), 1)) for o in scene.objects]
    print(f"wrote {out} ({out.stat().st_size / 1e6:.2f} MB); blender frame {dt:.1f} s; "
          f"label IoU per object {[round(x, 4) for x in agree]}")


if __name__ == "__main__":
    main()
