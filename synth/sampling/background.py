"""Background geometry with real depth - a textured table, a floor and room walls at sampled
distances - and a distant environment image."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from synth.assets.registry import BUNDLED
from synth.confinement import check_confined
from synth.errors import SynthError
from synth.geometry import axis_angle, make_transform
from synth.sampling.rng import uniform
from synth.scene import Environment, Material, Surface
from synth.spec.schema import Background

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")


def texture_pools(bg: Background, name: str) -> dict[str, list[Path]]:
    """Texture candidates per surface kind: the bundled ones, or the user's folders for all."""
    if bg.textures:
        files: list[Path] = []
        for i, folder in enumerate(bg.textures):
            f = Path(folder)
            check_confined(f, f"{name}: background.textures[{i}]")
            if not f.is_dir():
                raise SynthError(f"{name}: background.textures[{i}]: folder not found: {folder}")
            files += sorted(p for p in f.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise SynthError(f"{name}: background.textures: no PNG/JPEG images in {bg.textures}")
        return {k: files for k in ("table", "wall", "floor")}
    tex = BUNDLED / "textures"
    return {
        "table": sorted(tex.glob("wood_*.png")) + [tex / "table_cloth.png"],
        "wall": sorted(tex.glob("wall_*.png")),
        "floor": sorted(tex.glob("floor_*.png")),
    }


HDR_SUFFIXES = (".exr",)


def environment_maps(bg: Background, name: str) -> list[Path]:
    """Equirectangular maps: bundled CC0 HDRIs by name, or the user's image files or folders
    (EXR, PNG or JPEG equirects)."""
    if bg.environment == "none":
        return []
    folder = BUNDLED / "environments"
    found = {p.stem: p for p in sorted(folder.glob("*.exr"))}
    if bg.environment == "all":
        return list(found.values())
    out = []
    for i, n in enumerate(bg.environment):
        p = Path(n)
        if n in found:
            out.append(found[n])
            continue
        check_confined(p, f"{name}: background.environment[{i}]")
        if p.is_file() and p.suffix.lower() in HDR_SUFFIXES + IMAGE_SUFFIXES:
            out.append(p)
        elif p.is_dir():
            imgs = sorted(x for x in p.rglob("*") if x.suffix.lower() in HDR_SUFFIXES + IMAGE_SUFFIXES)
            if not imgs:
                raise SynthError(f"{name}: background.environment[{i}]: no EXR/PNG/JPEG images in {n}")
            out += imgs
        else:
            raise SynthError(f"{name}: background.environment[{i}]: unknown map {n!r} "
                             f"(known: {', '.join(found) or 'none installed'}; or a path to images)")
    return out


def check_background_images(spec, sampler, name: str) -> None:
    """Decode every user texture and environment image once (as the renderers will), so a
    corrupt or unreadable file is refused by ``validate`` as by ``generate``, naming the field."""
    from synth.assets.images import environment_ldr, load_hdr, load_texture
    bg = spec.background
    folders = [Path(f).resolve() for f in bg.textures]
    for p in sorted({p for pool in sampler.pools.values() for p in pool}) if bg.textures else []:
        i = next((k for k, f in enumerate(folders) if Path(p).resolve().is_relative_to(f)), 0)
        try:
            load_texture(Path(p))
        except SynthError as exc:
            raise SynthError(f"{name}: background.textures[{i}]: {exc}") from None
    if isinstance(bg.environment, list):
        for p in sampler.envs:
            if Path(p).is_relative_to(BUNDLED):
                continue
            i = next((k for k, n in enumerate(bg.environment)
                      if Path(p).resolve() == Path(n).resolve() or Path(p).resolve().is_relative_to(Path(n).resolve())), 0)
            try:
                load_hdr(Path(p)) if Path(p).suffix.lower() in HDR_SUFFIXES else environment_ldr(Path(p))
            except SynthError as exc:
                raise SynthError(f"{name}: background.environment[{i}]: {exc}") from None


def _pick(rng, pool):
    return pool[int(rng.integers(len(pool)))] if pool else None


def sample_background(bg: Background, pools, envs, table: bool, floor_z: float, centre_xy,
                      rng: np.random.Generator) -> tuple[tuple[Surface, ...], Environment, tuple[float, float] | None]:
    """Surfaces and environment for one scene. Returns (surfaces, environment, table size or
    None without a table)."""
    surfaces = []
    table_xy = None
    cx, cy = centre_xy
    if table and bg.table is not None:
        table_xy = (uniform(rng, bg.table.size_x), uniform(rng, bg.table.size_y))
        surfaces.append(Surface("table", make_transform(t=[0.0, 0.0, 0.0]), table_xy, _pick(rng, pools["table"]),
                                tile_m=uniform(rng, (0.4, 0.8)), material=Material(roughness=0.7, specular=0.2)))
    hx, hy = uniform(rng, bg.room.half_size), uniform(rng, bg.room.half_size)
    if bg.floor:
        surfaces.append(Surface("floor", make_transform(t=[cx, cy, floor_z]), (2 * hx, 2 * hy),
                                _pick(rng, pools["floor"]), tile_m=uniform(rng, (0.5, 1.2))))
    if rng.random() < bg.walls_probability:
        wall_tex = _pick(rng, pools["wall"])
        h = bg.room.height
        zc = floor_z + h / 2
        # four walls facing the room's centre; local +z is the wall normal
        for k, (pos, half_w) in enumerate((((cx, cy + hy), hx), ((cx - hx, cy), hy), ((cx, cy - hy), hx),
                                           ((cx + hx, cy), hy))):
            R = axis_angle((0, 0, 1), np.pi / 2 * k) @ axis_angle((1, 0, 0), np.pi / 2)
            surfaces.append(Surface(f"wall_{k}", make_transform(R, [pos[0], pos[1], zc]), (2 * half_w, h),
                                    wall_tex, tile_m=uniform(rng, (0.8, 1.6))))
    env_path = _pick(rng, envs)
    env = Environment(env_path, rotation=float(rng.uniform(0, 2 * np.pi)), strength=1.0)
    return tuple(surfaces), env, table_xy
