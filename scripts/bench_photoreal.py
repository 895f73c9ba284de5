#!/usr/bin/env python
"""How close the raster backend's images are to Cycles': the same FrameScenes through both.

    .venv/bin/python scripts/bench_photoreal.py [--scenes plain_table dttd hdri]
        [--frames 6] [--resolution 640 360] [--samples 32] [--raster-only]
        [--set render.shadows=false ...] [--save DIR]

Per scene of a fixed set (``SCENES``: a plain grey table under one light with three objects on
it; the DTTD-style spec; the same under an HDRI only), ``--frames`` frames are sampled once and
rendered by ``raster`` and by ``blender`` (Cycles, ``--samples`` paths per pixel + OIDN) through
the same undistorted camera. Per frame:

* PSNR and SSIM (luma, 7x7 Gaussian windows) of the raster image against Cycles', over the
  whole image and over the *ring*: the background pixels within ``RING`` pixels of an object
  (scaled with the width from 15 px at 1280) - where cast shadows and contact darkening are;
* the *contact darkening* of each image: the mean linear luminance of the ring over that of the
  band beyond it (``RING`` to 3 x ``RING`` pixels out), and the difference raster - Cycles.

Prints the per-scene medians over the frames (the contact-darkening difference as the median of
the absolute per-frame differences). ``--set KEY=VALUE`` overrides spec fields (dotted), e.g.
``render.shadows=false`` for the raster image without shadows; ``--save DIR`` writes each frame's
raster | Cycles | difference strip.

``--speed N``: instead, the raster backend's own cost of the effects on the DTTD-style spec at its
full resolution: N frames rendered in one process with every effect off, shadows only,
shadows + AO, and all three (+ IBL), alternating frame by frame (a loaded machine's drift hits all three
alike); the median milliseconds of each and their ratios. The whole job's frames/s (encoding,
writing, sensor) is ``bench_generate.py --against REV``'s business.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from synth.assets import AssetLibrary  # noqa: E402
from synth.render.base import create_renderer  # noqa: E402
from synth.sampling.frame import FrameSampler  # noqa: E402
from synth.spec.load import load_spec, parse_spec  # noqa: E402

RING_AT_1280 = 15

PLAIN_TABLE = {
    "version": 1,
    "dataset": {"name": "plain_table", "scenes": 64, "frames_per_scene": 1, "seed": 5},
    "camera": {"preset": "azure_kinect_720p"},
    "sensor": "ideal",
    "objects": [{"assets": ["cheez-it_box", "mustard", "tomato_can"], "count": 3}],
    "placement": {"mode": "tabletop", "spread": 0.18, "min_gap": 0.03},
    "camera_motion": {"mode": "random_views", "distance": [0.7, 1.0], "elevation_deg": [35, 60]},
    "background": {"table": {"size_x": 1.2, "size_y": 0.8}, "walls_probability": 0.0, "floor": True,
                   "environment": "none", "textures": ["@GREY@"]},
    "lighting": {"count": 1, "intensity": 0.9, "ambient": 0.3, "elevation_deg": [45, 70], "kelvin": 5500},
    "materials": {"roughness": 0.6, "specular": 0.3},
}


def scene_specs(tmp: Path) -> dict[str, dict]:
    import cv2
    grey = tmp / "grey"
    grey.mkdir(exist_ok=True)
    cv2.imwrite(str(grey / "grey.png"), np.full((16, 16, 3), 150, np.uint8))
    plain = yaml.safe_load(yaml.safe_dump(PLAIN_TABLE).replace("'@GREY@'", str(grey)).replace("@GREY@", str(grey)))
    dttd = load_spec(ROOT / "scene_specs" / "dttd_synthetic.yaml").model_dump(mode="json")
    dttd["sensor"] = {"name": "ideal"}
    hdri = yaml.safe_load(yaml.safe_dump(plain))
    hdri["dataset"]["name"] = "hdri"
    hdri["background"]["environment"] = ["sunset"]
    hdri["background"]["walls_probability"] = 0.0
    hdri["lighting"]["intensity"] = 0.0
    hdri["lighting"]["ambient"] = 1.0
    return {"plain_table": plain, "dttd": dttd, "hdri": hdri}


def apply_sets(data: dict, sets: list[str]) -> dict:
    for kv in sets:
        key, value = kv.split("=", 1)
        node = data
        *path, last = key.split(".")
        for k in path:
            node = node.setdefault(k, {})
        node[last] = yaml.safe_load(value)
    return data


def linear_luma(rgb: np.ndarray) -> np.ndarray:
    lin = (rgb.astype(np.float64) / 255.0) ** 2.2
    return lin @ np.array([0.2126, 0.7152, 0.0722])


def ssim_map(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """SSIM (Wang et al. 2004) of two uint8 RGB images' Rec.601 luma, Gaussian 7x7, sigma 1.5."""
    import cv2
    w = np.array([0.299, 0.587, 0.114])
    x, y = a.astype(np.float64) @ w, b.astype(np.float64) @ w
    g = lambda im: cv2.GaussianBlur(im, (7, 7), 1.5)  # noqa: E731
    mx, my = g(x), g(y)
    sxx, syy, sxy = g(x * x) - mx * mx, g(y * y) - my * my, g(x * y) - mx * my
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)


def regions(ids: np.ndarray, depth: np.ndarray, ring: int):
    import cv2
    obj = (ids > 0).astype(np.uint8)
    disk = lambda r: cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))  # noqa: E731
    near = cv2.dilate(obj, disk(ring)) > 0
    far = cv2.dilate(obj, disk(3 * ring)) > 0
    bg = (ids == 0) & (depth > 0)
    return near & bg, far & ~near & bg


def contact(rgb: np.ndarray, ring_m: np.ndarray, band_m: np.ndarray) -> float:
    L = linear_luma(rgb)
    return float(L[ring_m].mean() / max(L[band_m].mean(), 1e-9))


def main():
    import cv2
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", nargs="+", default=["plain_table"])
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--resolution", type=int, nargs=2, default=[640, 360])
    ap.add_argument("--samples", type=int, default=32)
    ap.add_argument("--set", action="append", default=[], help="KEY=VALUE spec override (dotted key)")
    ap.add_argument("--save", default=None, help="folder for raster | Cycles | difference strips")
    ap.add_argument("--cycles-cache", default=None, help="folder caching the Cycles images (.npz) between runs")
    ap.add_argument("--speed", type=int, default=0, help="raster cost of the effects over N DTTD frames instead")
    args = ap.parse_args()
    if args.speed:
        return speed(args.speed)
    W, H = args.resolution
    ring = max(2, round(RING_AT_1280 * W / 1280))
    tmp = Path(tempfile.mkdtemp(prefix="synth-photoreal-"))
    specs = scene_specs(tmp)
    lib = AssetLibrary.load()
    raster = blender = None
    print(f"{W}x{H}, ring {ring} px, Cycles {args.samples} spp + OIDN; overrides {args.set or 'none'}")
    print(f"{'scene':<12} {'PSNR':>6} {'SSIM':>6} {'ringPSNR':>8} {'ringSSIM':>8} {'cd raster':>9} {'cd Cycles':>9} "
          f"{'|diff|':>7}")
    for name in args.scenes:
        data = yaml.safe_load(yaml.safe_dump(specs[name]))
        # every effect on unless --set says otherwise (the spec's defaults keep only the cheap AO)
        data.setdefault("render", {}).update(shadows=True, ambient_occlusion=True, ibl=True)
        data = apply_sets(data, args.set)
        data["camera"]["resolution"] = [W, H]
        data.setdefault("render", {}).setdefault("blender", {})["samples"] = args.samples
        spec = parse_spec(data, f"{name}.yaml")
        sampler = FrameSampler(spec, lib, name)
        c = sampler.camera
        cam = type(c)(c.width, c.height, c.fx, c.fy, c.cx, c.cy)      # no distortion: both the same pinhole
        kw = dict(settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)
        raster = create_renderer("raster", **kw)
        rows = []
        for k in range(args.frames):
            s, f = divmod(k, spec.dataset.frames_per_scene)
            scene = sampler.frame(s, f)
            a = raster.render(scene, cam)
            cache = Path(args.cycles_cache) / f"{name}_{W}x{H}_{args.samples}_{k}.npz" if args.cycles_cache else None
            if cache is not None and cache.exists():
                z = np.load(cache)
                b_rgb, b_ids = z["rgb"], z["ids"]
            else:
                if blender is None:
                    blender = create_renderer("blender", **kw)
                b = blender.render(scene, cam)
                b_rgb, b_ids = b.rgb, b.ids
                if cache is not None:
                    cache.parent.mkdir(parents=True, exist_ok=True)
                    np.savez_compressed(cache, rgb=b_rgb, ids=b_ids)
            ring_m, band_m = regions(a.ids, a.depth, ring)
            smap = ssim_map(a.rgb, b_rgb)
            cd_a, cd_b = contact(a.rgb, ring_m, band_m), contact(b_rgb, ring_m, band_m)
            rows.append((psnr(a.rgb, b_rgb), float(smap.mean()), psnr(a.rgb[ring_m], b_rgb[ring_m]),
                         float(smap[ring_m].mean()), cd_a, cd_b, abs(cd_a - cd_b)))
            if args.save:
                out = Path(args.save)
                out.mkdir(parents=True, exist_ok=True)
                diff = np.clip(np.abs(a.rgb.astype(int) - b_rgb.astype(int)) * 4, 0, 255).astype(np.uint8)
                cv2.imwrite(str(out / f"{name}_{k:02d}.png"), np.hstack([a.rgb, b_rgb, diff])[:, :, ::-1])
        raster.close()
        med = [statistics.median(r[i] for r in rows) for i in range(7)]
        print(f"{name:<12} {med[0]:6.2f} {med[1]:6.3f} {med[2]:8.2f} {med[3]:8.3f} {med[4]:9.3f} {med[5]:9.3f} "
              f"{med[6]:7.3f}")
    if blender is not None:
        blender.close()


def speed(frames: int) -> None:
    import time
    data = load_spec(ROOT / "scene_specs" / "dttd_synthetic.yaml").model_dump(mode="json")
    variants = {"off": dict(shadows=False, ambient_occlusion=False, ibl=False),
                "shadows": dict(shadows=True, ambient_occlusion=False, ibl=False),
                "shadows+ao": dict(shadows=True, ambient_occlusion=True, ibl=False),
                "all (+ibl)": dict(shadows=True, ambient_occlusion=True, ibl=True)}
    lib = AssetLibrary.load()
    rs, times = {}, {k: [] for k in variants}
    for k, v in variants.items():
        d = yaml.safe_load(yaml.safe_dump(data))
        d["render"].update(v)
        spec = parse_spec(d, "dttd.yaml")
        rs[k] = create_renderer("raster", settings=spec.render, znear=spec.camera.znear, zfar=spec.camera.zfar)
    sampler = FrameSampler(spec, lib, "dttd")
    cam = sampler.camera.render_camera()
    for i in range(frames + 2):
        scene = sampler.frame(i // 20, i % 20)
        for k, r in rs.items():
            t = time.perf_counter()
            r.render(scene, cam)
            if i >= 2:                                    # the first frames load meshes and textures
                times[k].append(time.perf_counter() - t)
    base = statistics.median(times["off"])
    print(f"DTTD spec, {cam.width}x{cam.height}, {frames} frames each, alternating; median ms per colour render:")
    for k, ts in times.items():
        m = statistics.median(ts)
        print(f"  {k:<11} {m * 1e3:7.1f} ms  ({m / base:.3f} x off)")


if __name__ == "__main__":
    main()
