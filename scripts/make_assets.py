#!/usr/bin/env python
"""Build the bundled assets reproducibly: ten textured household objects standing in for
DTTD's ten, background textures, and the CC0 environment maps.

    .venv/bin/python scripts/make_assets.py [--out assets]

Objects are procedural (boxes, cans, a bottle, two markers) with printed-label textures drawn
with Pillow, in metres, origin at the bounding-box centre, Z up along the object's height.
Each object folder gets ``<name>.obj/.mtl/.png``, ``points.xyz`` (50,000 surface samples, like
DTTD) and ``model_info.json`` (diameter, extents, symmetry, stable resting poses).
Everything is seeded: running the script twice gives identical files.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import sys
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
import synth  # noqa: E402,F401  (first: the numeric pins, so the model info is every CPU's)

import numpy as np  # noqa: E402
from PIL import Image, ImageDraw, ImageFilter, ImageFont  # noqa: E402
from synth.assets.mesh import sample_surface  # noqa: E402
from synth.assets.model_info import compute_model_info  # noqa: E402
from synth.dataset.layout import DTTDWriter  # noqa: E402
TEX = 1024

# name, kind, geometry (metres), label colours, brand text. Order = classes.txt = ids 1..10.
OBJECTS = [
    ("mac_cheese", "box", (0.14, 0.04, 0.19), ((20, 70, 200), (255, 210, 0)), "MAC & CHEESE"),
    ("tomato_can", "can", (0.034, 0.10), ((200, 20, 20), (250, 245, 230)), "TOMATO SOUP"),
    ("cereal_box", "box", (0.20, 0.08, 0.31), ((240, 240, 235), (200, 30, 40)), "CORN FLAKES"),
    ("clam_can", "can", (0.044, 0.085), ((235, 235, 225), (30, 60, 160)), "CLAM CHOWDER"),
    ("spam_can", "tin", (0.10, 0.055, 0.085), ((20, 50, 140), (250, 200, 30)), "SPAM"),
    ("cheez-it_box", "box", (0.16, 0.06, 0.22), ((225, 30, 30), (255, 220, 40)), "CHEEZ-IT"),
    ("mustard", "bottle", (0.095, 0.06, 0.19), ((250, 210, 20), (40, 40, 160)), "MUSTARD"),
    ("pop-tarts_box", "box", (0.14, 0.04, 0.19), ((40, 150, 230), (255, 255, 255)), "POP-TARTS"),
    ("black_expo_marker", "marker", (0.0095, 0.125), ((25, 25, 25), (230, 230, 230)), "EXPO"),
    ("pink_expo_marker", "marker", (0.0095, 0.125), ((240, 80, 160), (255, 255, 255)), "EXPO"),
]


def font(size: int) -> ImageFont.FreeTypeFont:
    return ImageFont.load_default(size=size)


def label_art(w: int, h: int, bg, fg, text: str, rng: np.random.Generator, small: bool = False) -> Image.Image:
    """A printed-package look: base colour, bands, a brand name, fine print and a barcode."""
    img = Image.new("RGB", (w, h), bg)
    d = ImageDraw.Draw(img)
    accent = tuple(int(c) for c in (np.array(fg) * 0.6 + np.array(bg) * 0.4))
    for _ in range(3):
        y0 = int(rng.uniform(0, h * 0.9))
        d.rectangle([0, y0, w, y0 + int(rng.uniform(0.02, 0.08) * h)], fill=accent)
    size = max(10, int(min(w / max(len(text), 1) * 1.5, h * (0.18 if not small else 0.5))))
    f = font(size)
    tw, th = d.textbbox((0, 0), text, font=f)[2:]
    d.text(((w - tw) / 2, h * 0.3 - th / 2), text, fill=fg, font=f, stroke_width=max(1, size // 20),
           stroke_fill=tuple(255 - c for c in fg))
    fine = font(max(8, size // 5))
    for i in range(6):
        words = " ".join("".join(chr(97 + int(c)) for c in rng.integers(0, 26, rng.integers(2, 8)))
                         for _ in range(6))
        d.text((w * 0.08, h * 0.55 + i * size * 0.25), words, fill=fg, font=fine)
    bx, by = int(w * 0.65), int(h * 0.78)
    for i, bw in enumerate(rng.integers(1, 4, 30)):
        x = bx + i * 4
        if x + bw < w:
            d.rectangle([x, by, x + bw, by + int(h * 0.12)], fill=(10, 10, 10))
    # printing texture: fine noise, so matching and PSNR see detail
    noise = rng.normal(0, 6, (h, w, 3))
    arr = np.clip(np.asarray(img, float) + noise, 0, 255).astype(np.uint8)
    return Image.fromarray(arr).filter(ImageFilter.GaussianBlur(0.6))


# --- geometry ------------------------------------------------------------------------

def box_mesh(sx, sy, sz):
    """Box with per-face UV cells in a 3x2 atlas. Returns v (N,3), uv (N,2), faces, cells."""
    hx, hy, hz = sx / 2, sy / 2, sz / 2
    # face: (normal axis, sign, u axis, v axis), corners in (u, v) order
    faces_def = [
        ("front", np.array([0, -1, 0]), np.array([1, 0, 0]), np.array([0, 0, 1]), (sx, sz)),
        ("back", np.array([0, 1, 0]), np.array([-1, 0, 0]), np.array([0, 0, 1]), (sx, sz)),
        ("right", np.array([1, 0, 0]), np.array([0, 1, 0]), np.array([0, 0, 1]), (sy, sz)),
        ("left", np.array([-1, 0, 0]), np.array([0, -1, 0]), np.array([0, 0, 1]), (sy, sz)),
        ("top", np.array([0, 0, 1]), np.array([1, 0, 0]), np.array([0, 1, 0]), (sx, sy)),
        ("bottom", np.array([0, 0, -1]), np.array([1, 0, 0]), np.array([0, -1, 0]), (sx, sy)),
    ]
    half = np.array([hx, hy, hz])
    V, UV, F, cells = [], [], [], []
    for i, (name, n, ua, va, (w, h)) in enumerate(faces_def):
        cu, cv = i % 3, i // 3
        c = n * half
        quad = []
        for du, dv in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            quad.append(c + ua * half * du + va * half * dv)
            UV.append(((cu + (du + 1) / 2 * 0.98 + 0.01) / 3, 1 - (cv + (1 - (dv + 1) / 2) * 0.98 + 0.01) / 2))
        b = len(V)
        V.extend(quad)
        F.extend([(b, b + 1, b + 2), (b, b + 2, b + 3)])
        cells.append((name, cu, cv, w, h))
    return np.array(V), np.array(UV), np.array(F), cells


def lathe_mesh(profile, segments=64, squash=(1.0, 1.0)):
    """Surface of revolution about Z from a (radius, z) profile running bottom to top.

    UVs: u around, v along the profile's arclength. A seam column is duplicated for UVs.
    """
    prof = np.asarray(profile, float)
    seg_len = np.r_[0, np.cumsum(np.linalg.norm(np.diff(prof, axis=0), axis=1))]
    vcoord = seg_len / seg_len[-1]
    ang = np.linspace(0, 2 * np.pi, segments + 1)
    V, UV = [], []
    for (r, z), vv in zip(prof, vcoord):
        for j, a in enumerate(ang):
            V.append((r * np.cos(a) * squash[0], r * np.sin(a) * squash[1], z))
            UV.append((j / segments, vv))
    V, UV = np.array(V), np.array(UV)
    F = []
    cols = segments + 1
    for i in range(len(prof) - 1):
        for j in range(segments):
            a, b = i * cols + j, i * cols + j + 1
            c, d = a + cols, b + cols
            if prof[i, 0] > 1e-9:
                F.append((a, b, d))
            if prof[i + 1, 0] > 1e-9:
                F.append((a, d, c))
    return V, UV, np.array(F)


def can_profile(r, h, rim=0.003):
    z0, z1 = -h / 2, h / 2
    return [(0, z0), (r - rim, z0), (r, z0 + rim), (r, z1 - rim), (r - rim, z1), (0, z1)]


def bottle_profile(h):
    # mustard bottle: body, shoulder, neck, cap (radii in metres of the wider axis)
    pts = [(0, 0), (0.044, 0.0), (0.047, 0.01), (0.048, 0.11), (0.040, 0.14), (0.022, 0.155),
           (0.016, 0.16), (0.016, 0.185), (0.006, 0.19), (0, 0.19)]
    return [(r, z - h / 2) for r, z in pts]


def marker_profile(r, h):
    z0 = -h / 2
    pts = [(0, 0), (r * 0.9, 0), (r, 0.004), (r, 0.085), (r * 1.12, 0.087), (r * 1.12, 0.118),
           (r * 0.7, 0.122), (0.002, 0.125), (0, 0.125)]
    return [(rr, z + z0) for rr, z in pts]


def build_object(name, kind, dims, colours, text, rng):
    bg, fg = colours
    if kind == "box":
        V, UV, F, cells = box_mesh(*dims)
        tex = Image.new("RGB", (TEX, TEX), bg)
        cw, ch = TEX // 3, TEX // 2
        for fname, cu, cv, w, h in cells:
            aspect = w / h
            ph = 512
            pw = max(32, int(ph * aspect))
            art = label_art(pw, ph, bg if fname not in ("top", "bottom") else fg,
                            fg if fname not in ("top", "bottom") else bg,
                            text if fname in ("front", "back") else text.split()[0], rng,
                            small=fname not in ("front", "back"))
            tex.paste(art.resize((cw, ch), Image.BICUBIC), (cu * cw, cv * ch))
    else:
        if kind == "can":
            prof, squash = can_profile(dims[0], dims[1]), (1.0, 1.0)
        elif kind == "tin":  # rounded-rectangle tin approximated by a squashed can
            prof, squash = can_profile(dims[0] / 2, dims[2]), (1.0, dims[1] / dims[0])
        elif kind == "bottle":
            prof, squash = bottle_profile(dims[2]), (1.0, dims[1] / dims[0])
        else:
            prof, squash = marker_profile(dims[0], dims[1]), (1.0, 1.0)
        V, UV, F = lathe_mesh(prof, segments=48 if kind != "marker" else 24, squash=squash)
        tex = label_art(TEX, TEX, bg, fg, text, rng)
        if kind == "marker":  # cap colour band
            d = ImageDraw.Draw(tex)
            d.rectangle([0, 0, TEX, int(TEX * 0.25)], fill=bg)
    V = V - (V.max(0) + V.min(0)) / 2  # origin at the bounding-box centre
    return V, UV, F, tex


def write_obj(path: Path, name: str, V, UV, F):
    lines = [f"# synth procedural object {name}", f"mtllib {name}.mtl", f"o {name}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in V]
    lines += [f"vt {u:.6f} {v:.6f}" for u, v in UV]
    lines.append(f"usemtl {name}")
    lines += [f"f {a + 1}/{a + 1} {b + 1}/{b + 1} {c + 1}/{c + 1}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")
    path.with_suffix(".mtl").write_text(
        f"newmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0.2 0.2 0.2\nNs 40\nmap_Kd {name}.png\n")


SYMMETRY = {"box": "box", "can": "cylinder", "marker": "cylinder", "tin": "box"}


# --- backgrounds ---------------------------------------------------------------------

def fbm(rng, h, w, octaves=5, base=4):
    out = np.zeros((h, w))
    for o in range(octaves):
        n = base * 2 ** o
        g = rng.random((n + 1, n + 1))
        img = np.asarray(Image.fromarray((g * 255).astype(np.uint8)).resize((w, h), Image.BICUBIC), float) / 255
        out += img / 2 ** o
    return out / out.max()


def background_textures(rng, size=512):
    tex = {}
    y = np.linspace(0, 1, size)[:, None]
    for i, (c0, c1) in enumerate([((120, 80, 45), (170, 120, 70)), ((90, 60, 35), (140, 100, 60))]):
        n = fbm(rng, size, size)
        grain = 0.5 + 0.5 * np.sin((y * 40 + n * 6) * np.pi)
        t = np.clip(grain * 0.7 + n * 0.3, 0, 1)[..., None]
        tex[f"wood_{i}"] = (np.array(c0) * (1 - t) + np.array(c1) * t).astype(np.uint8)
    for i, c in enumerate([(200, 200, 195), (185, 195, 205), (215, 205, 185)]):
        n = fbm(rng, size, size, base=8)
        tex[f"wall_{i}"] = np.clip(np.array(c) * (0.9 + 0.1 * n[..., None]), 0, 255).astype(np.uint8)
    for i, (c0, c1) in enumerate([((60, 60, 65), (200, 200, 200)), ((150, 40, 40), (230, 220, 200))]):
        x = np.arange(size)
        check = ((x[None, :] // (size // 8) + x[:, None] // (size // 8)) % 2)[..., None]
        n = fbm(rng, size, size, base=16)[..., None]
        tex[f"floor_{i}"] = np.clip((np.array(c0) * check + np.array(c1) * (1 - check)) * (0.85 + 0.15 * n),
                                    0, 255).astype(np.uint8)
    n = fbm(rng, size, size, base=32)[..., None]
    tex["table_cloth"] = np.clip(np.array((70, 110, 80)) * (0.8 + 0.4 * n), 0, 255).astype(np.uint8)
    return tex


def find_bpy_worlds() -> Path | None:
    import importlib.util
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        return None
    for loc in spec.submodule_search_locations:
        for p in Path(loc).glob("*/datafiles/studiolights/world"):
            return p
    return None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=ROOT / "assets")
    ap.add_argument("--points", type=int, default=50000)
    args = ap.parse_args()
    out: Path = args.out
    objs = out / "objects"
    objs.mkdir(parents=True, exist_ok=True)
    for oid, (name, kind, dims, colours, text) in enumerate(OBJECTS, start=1):
        seed = int.from_bytes(hashlib.sha256(name.encode()).digest()[:8], "little")
        rng = np.random.default_rng(seed)
        # the two markers share geometry and differ in texture, as in DTTD
        V, UV, F, tex = build_object(name, kind, dims, colours, text, rng)
        d = objs / name
        d.mkdir(exist_ok=True)
        write_obj(d / f"{name}.obj", name, V, UV, F)
        tex.save(d / f"{name}.png", optimize=False, compress_level=6)
        pts = sample_surface(V, F, args.points, np.random.default_rng(seed + 1))[0]
        np.savetxt(d / "points.xyz", pts, fmt="%.6f")
        info = compute_model_info(V, F, name=name, symmetry=SYMMETRY.get(kind, "none"), digits=6)
        info = info.with_(extra={"id": oid})
        (d / "model_info.json").write_text(json.dumps(info.to_json(), indent=1) + "\n")
        print(f"{oid:2d} {name:18s} {len(F):6d} faces  extents {list(info.extents)}")
    DTTDWriter(out).write_classes([o[0] for o in OBJECTS])

    tdir = out / "textures"
    tdir.mkdir(exist_ok=True)
    for tname, arr in background_textures(np.random.default_rng(7)).items():
        Image.fromarray(arr).save(tdir / f"{tname}.png", compress_level=6)
    print(f"background textures -> {tdir}")

    worlds = find_bpy_worlds()
    edir = out / "environments"
    if worlds is None:
        print("bpy not installed: environment maps not copied (run after the set-up)")
    else:
        edir.mkdir(exist_ok=True)
        for f in sorted(worlds.glob("*.exr")) + [worlds / "license.txt"]:
            shutil.copyfile(f, edir / f.name)
        print(f"environment maps (CC0) -> {edir}")


if __name__ == "__main__":
    main()
