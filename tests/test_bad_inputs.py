"""The bad-input corpus (issue 10): every kind of bad spec, model or image is refused before
anything is written - exit 2, one line naming the file and the field, no traceback - by
``synth validate`` and ``synth generate --frames 1`` alike, without hanging and within 1 GB; or, for the
inputs that may proceed, a consistent dataset that ``synth check`` passes.

Each case is one row of CASES: an id, the spec (overrides of a tiny base spec, or raw YAML
text), an optional setup that writes files (models, images, libraries) into the case's folder,
and the text the error line must hold. Both commands run in one process per case
(tests/corpus_driver.py), so the table stays fast.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pytest
import yaml

from conftest import REPO, merge

pytestmark = pytest.mark.slow      # the bad-input corpus: one CLI process per case: not in the everyday `-m "not slow"` set

TINY = {
    "version": 1,
    "dataset": {"name": "c", "scenes": 1, "frames_per_scene": 1, "seed": 1},
    "camera": {"preset": "azure_kinect_720p", "resolution": [64, 36]},
    "sensor": "ideal",
    "backend": "raster",
    "objects": [{"assets": ["mustard", "tomato_can"], "count": 1}],
    "placement": {"mode": "tabletop", "spread": 0.2},
    "camera_motion": {"mode": "random_views", "distance": [0.6, 0.9]},
}

MAX_SECONDS = 120.0        # a hang guard only: a loaded machine must not fail the suite
MAX_MB = 1024.0


@dataclass
class Case:
    id: str
    spec: dict | str | Callable = field(default_factory=dict)   # overrides, YAML text, or f(folder) -> either
    message: str = ""                                            # text the one error line holds
    setup: Callable[[Path], None] | None = None
    proceed: bool = False                                        # a consistent dataset instead of an error
    args: tuple = ()                                             # extra generate arguments
    env: dict = field(default_factory=dict)                      # extra environment


CASES: list[Case] = [
    # --- values that validate today but make nonsense ---------------------------------------
    Case("distance_zero", {"camera_motion": {"distance": [0, 0.9]}}, "camera_motion.distance: must lie in (0,"),
    Case("distance_negative", {"camera_motion": {"distance": -1}}, "camera_motion.distance: must lie in (0,"),
    Case("distance_beyond_zfar", {"camera_motion": {"distance": [0.6, 30]}},
         "camera_motion.distance: 30.0 m is beyond the far plane"),
    Case("distance_inside_znear", {"camera": {"znear": 0.7}}, "camera_motion.distance: 0.6 m is inside the near"),
    Case("orbit_height_negative", {"camera_motion": {"mode": "orbit", "height": [-1, 0.5]}},
         "camera_motion.height: must lie in [0,"),
    Case("znear_ge_zfar", {"camera": {"znear": 5, "zfar": 2}}, "camera: znear (5.0) must be < zfar (2.0)"),
    Case("znear_inf", {"camera": {"znear": float("inf")}}, "camera.znear: input should be a finite number"),
    Case("zfar_huge", {"camera": {"zfar": 1e30}}, "camera.zfar: input should be less than or equal to 10000"),
    Case("spread_inf", {"placement": {"spread": float("inf")}}, "placement.spread: input should be a finite number"),
    Case("table_size_zero", {"background": {"table": {"size_x": 0}}}, "background.table.size_x: must lie in (0,"),
    Case("table_size_nan", {"background": {"table": {"size_y": [0.5, float("nan")]}}},
         "background.table.size_y[1]: input should be a finite number"),
    Case("table_height_negative", {"background": {"table": {"height": -0.5}}},
         "background.table.height: input should be greater than 0"),
    Case("room_size_zero", {"background": {"room": {"half_size": 0}}}, "background.room.half_size: must lie in (0,"),
    Case("room_nan", {"background": {"room": {"half_size": [1, float("nan")]}}},
         "background.room.half_size[1]: input should be a finite number"),
    Case("light_count_zero", {"lighting": {"count": 0}}, "lighting.count: must lie in [1, 64]"),
    Case("light_count_huge", {"lighting": {"count": 100000}}, "lighting.count: must lie in [1, 64]"),
    Case("intensity_negative", {"lighting": {"intensity": -1}}, "lighting.intensity: must lie in [0,"),
    Case("intensity_inf", {"lighting": {"intensity": float("inf")}}, "lighting.intensity[0]: input should be a finite number, got inf"),
    Case("ambient_negative", {"lighting": {"ambient": [-1, 0]}}, "lighting.ambient: must lie in [0,"),
    Case("kelvin_zero", {"lighting": {"kelvin": 0}}, "lighting.kelvin: must lie in [1000, 40000]"),
    Case("kelvin_nan", {"lighting": {"kelvin": [3000, float("nan")]}}, "lighting.kelvin[1]: input should be a finite"),
    Case("light_elevation_nan", {"lighting": {"elevation_deg": float("nan")}},
         "lighting.elevation_deg[0]: input should be a finite"),
    Case("roughness_nan", {"materials": {"roughness": [0.2, float("nan")]}},
         "materials.roughness[1]: input should be a finite"),
    Case("roughness_above_1", {"materials": {"roughness": [0.2, 3]}}, "materials.roughness: must lie in [0, 1]"),
    Case("value_nan", {"materials": {"value": float("nan")}}, "materials.value[0]: input should be a finite number, got nan"),
    Case("value_zero", {"materials": {"value": 0}}, "materials.value: must lie in (0,"),
    Case("distance_nan", {"camera_motion": {"distance": [0.6, float("nan")]}},
         "camera_motion.distance[1]: input should be a finite number"),
    Case("height_inf", {"camera_motion": {"height": float("inf")}}, "camera_motion.height[0]: input should be a finite number, got inf"),
    Case("elevation_out_of_range", {"camera_motion": {"elevation_deg": [10, 200]}},
         "camera_motion.elevation_deg: must lie in [-90, 90]"),
    Case("fx_nan", {"camera": {"fx": float("nan")}}, "camera.fx: input should be a finite number"),
    Case("cx_inf", {"camera": {"cx": float("inf")}}, "camera.cx: input should be a finite number"),
    Case("distortion_nan", {"camera": {"distortion": [0.1, 0.0, 0.0, 0.0, float("nan")]}},
         "camera.distortion[4]: input should be a finite number"),
    Case("free_volume_behind_camera", {"placement": {"mode": "free", "volume": {"center": [0, 0, -1]}}},
         "placement.volume: its depth span"),
    Case("free_volume_nan", {"placement": {"mode": "free", "volume": {"extent": [0.1, float("nan"), 0.1]}}},
         "placement.volume.extent[1]: input should be a finite number"),
    Case("scale_inf", {"objects": [{"assets": ["mustard"], "scale": float("inf")}]},
         "objects[0].scale: input should be a finite number"),
    Case("mix_inf", {"placement": {"mode": "free", "mix": {"single": float("inf")}}},
         "placement.mix.single: input should be a finite number"),
    Case("sensor_param_nan", {"sensor": {"name": "azure_kinect_nfov_unbinned", "params": {"bias_mm": float("nan")}}},
         "sensor.params.bias_mm: input should be a finite number"),
    Case("sensor_param_misspelt", {"sensor": {"name": "azure_kinect_nfov_unbinned", "params": {"sigma_1m": 2}}},
         "sensor.params.sigma_1m: unknown field (did you mean sigma_1m_mm?)"),
    Case("sensor_param_out_of_range", {"sensor": {"name": "iphone_lidar", "params": {"max_range_m": -1}}},
         "sensor.params.max_range_m: input should be greater than 0"),
    Case("sensor_param_string_number", {"sensor": {"name": "iphone_lidar", "params": {"sigma_mm": "2"}}},
         "sensor.params.sigma_mm: input should be a valid number"),
    # --- counts ----------------------------------------------------------------------------
    Case("scenes_1e12", {"dataset": {"scenes": 10 ** 12}}, "dataset.scenes: input should be less than or equal to"),
    Case("frames_total_too_many", {"dataset": {"scenes": 100000, "frames_per_scene": 100}},
         "dataset: scenes x frames_per_scene = 10000000 frames; at most 1000000"),
    Case("group_count_huge", {"objects": [{"assets": "all", "count": [1, 10 ** 9]}]},
         "objects[0].count: at most 1000 objects per group"),
    # --- the same object twice ---------------------------------------------------------------
    Case("same_asset_twice", {"objects": [{"assets": ["mustard", "mustard"], "count": 2}]},
         "objects[0].assets[1]: 'mustard' is already assets[0] of this group"),
    Case("same_asset_by_name_and_id", lambda d: {"objects": [{"assets": ["mustard", _asset_id("mustard")],
                                                              "count": 1}]},
         "objects[0].assets[1]: 'mustard' is already assets[0] of this group"),
    Case("groups_share_assets", {"objects": [{"assets": ["mustard"], "count": 1},
                                             {"assets": ["mustard", "tomato_can"], "count": 2}]},
         "objects[1].count: earlier groups may take 1 of this group's 2 assets"),
    # --- YAML itself -------------------------------------------------------------------------
    Case("duplicate_key_top", "dataset: {name: a}\nobjects: [{assets: [mustard], count: 1}]\ndataset: {name: b}\n",
         "line 3: duplicate key 'dataset' (first on line 1)"),
    Case("duplicate_key_nested", "camera:\n  resolution: [64, 36]\n  znear: 0.1\n  znear: 0.2\n",
         "line 4: duplicate key 'znear' (first on line 3)"),
    Case("alias_bomb_in_sensor_params",
         "a: &a [x, x, x, x, x, x, x, x, x, x]\nb: &b [*a, *a, *a, *a, *a, *a, *a, *a, *a, *a]\n"
         "c: &c [*b, *b, *b, *b, *b, *b, *b, *b, *b, *b]\nd: &d [*c, *c, *c, *c, *c, *c, *c, *c, *c, *c]\n"
         "e: &e [*d, *d, *d, *d, *d, *d, *d, *d, *d, *d]\nf: &f [*e, *e, *e, *e, *e, *e, *e, *e, *e, *e]\n"
         "sensor: {name: azure_kinect_nfov_unbinned, params: {preset_gain: *f}}\n",
         "the document expands to more than 100000 values"),
    Case("alias_recursive", "camera: &c {resolution: [64, 36], extra: *c}\n", "an alias refers to the node"),
]


def _broken_png(d: Path, name: str = "tex/broken.png") -> Path:
    p = d / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes((REPO / "assets" / "textures" / "floor_0.png").read_bytes()[:3000])   # truncated
    return p


def _junk(d: Path, name: str, n: int = 600) -> Path:
    p = d / name
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(bytes((i * 7919) % 251 for i in range(n)))
    return p


CASES += [
    # --- images validate must decode as generate does ----------------------------------------
    Case("background_texture_truncated", lambda d: {"background": {"textures": [str(d / "tex")]}},
         "background.textures[0]: ", setup=lambda d: _broken_png(d)),
    Case("background_texture_not_an_image", lambda d: {"background": {"textures": [str(d / "ok"), str(d / "tex")]}},
         "background.textures[1]: ", setup=lambda d: (_junk(d, "tex/noise.jpg"), _broken_png(d, "ok/x.txt"))),
    Case("environment_exr_corrupt", lambda d: {"background": {"environment": [str(d / "env.exr")]}},
         "background.environment[0]: ", setup=lambda d: _junk(d, "env.exr")),
    Case("environment_png_corrupt", lambda d: {"background": {"environment": ["studio", str(d / "envs")]}},
         "background.environment[1]: ", setup=lambda d: _broken_png(d, "envs/sky.png")),
    # --- memory -------------------------------------------------------------------------------
    Case("resolution_needs_more_memory_than_there_is", {"camera": {"resolution": [8192, 8192]}},
         "camera.resolution: 8192x8192 needs about 13.", env={"SYNTH_MEMORY_MB": "4000"}),
    Case("workers_capped_to_what_fits", {"camera": {"resolution": [512, 512]}}, proceed=True,
         args=("--workers", "2"), env={"SYNTH_MEMORY_MB": "700"}),
]


def _cube(size: float = 0.1):
    import trimesh
    c = trimesh.creation.box((size, size, size))
    return c.vertices.tolist(), c.faces.tolist()


def _obj(d: Path, name: str, V, F, header: str = "", folder: str = "models") -> Path:
    p = d / folder / name / f"{name}.obj"
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(header + "".join(f"v {x!r} {y!r} {z!r}\n" for x, y, z in V)
                 + "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in F))
    return p


def _textured(d: Path, name: str, texture: bytes | None) -> Path:
    V, F = _cube()
    p = _obj(d, name, V, F, header=f"mtllib {name}.mtl\nusemtl m\n")
    (p.parent / f"{name}.mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {name}.png\n")
    if texture is not None:
        (p.parent / f"{name}.png").write_bytes(texture)
    return p


def _flat(d: Path) -> None:          # a plane of 8 triangles
    V = [[x * 0.05, y * 0.05, 0.0] for y in range(3) for x in range(3)]
    F = [[y * 3 + x, y * 3 + x + 1, y * 3 + x + 4] for y in range(2) for x in range(2)] + \
        [[y * 3 + x, y * 3 + x + 4, y * 3 + x + 3] for y in range(2) for x in range(2)]
    _obj(d, "plane", V, F)


def _library(d: Path, classes: str, objects: dict[str, Callable[[Path], None]]) -> None:
    (d / "lib" / "objects").mkdir(parents=True, exist_ok=True)
    (d / "lib" / "classes.txt").write_text(classes)
    for name, make in objects.items():
        make(d / "lib" / "objects" / name)


def _copy_mustard(dst: Path, corrupt_mesh: bool = False) -> None:
    import shutil
    shutil.copytree(REPO / "assets" / "objects" / "mustard", dst)
    if corrupt_mesh:
        for p in dst.glob("*.obj"):
            p.rename(dst / "mustard.obj")
        (dst / "mustard.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 2 4\nf 2 3 4\n")


def _uses(name: str, lib: bool = False):
    return lambda d: {"asset_library": str(d / "lib")} | {"objects": [{"assets": [name], "count": 1}]} if lib else \
        {"asset_folders": [str(d / "models")], "objects": [{"assets": [name], "count": 1}]}


V_CUBE, F_CUBE = _cube()
CASES += [
    # --- models: degenerate, non-volumetric, absurd (hung validate and generate before) ------
    Case("model_inward_wound", _uses("inward"), "inward.obj: model's faces are wound inwards",
         setup=lambda d: _obj(d, "inward", V_CUBE, [f[::-1] for f in F_CUBE])),
    Case("model_flat_plane", _uses("plane"), "plane.obj: model is flat (no volume)", setup=_flat),
    Case("model_two_triangles", _uses("quad"), "quad.obj: model has 2 face(s); a solid needs at least 4",
         setup=lambda d: _obj(d, "quad", [[0, 0, 0], [.1, 0, 0], [.1, .1, 0], [0, .1, 0]], [[0, 1, 2], [0, 2, 3]])),
    Case("model_huge_coordinates", _uses("huge"), "huge.obj: model coordinates reach 5e+29",
         setup=lambda d: _obj(d, "huge", [[c * 1e31 for c in v] for v in V_CUBE], F_CUBE)),
    Case("model_zero_area", _uses("dot"), "dot.obj: model has no surface area",
         setup=lambda d: _obj(d, "dot", [[0.01, 0.01, 0.01]] * 4, [[0, 1, 2], [0, 2, 3], [0, 1, 3], [1, 2, 3]])),
    Case("model_nan_vertex", _uses("nanv"), "nanv.obj: model has non-finite vertex coordinates",
         setup=lambda d: _obj(d, "nanv", V_CUBE[:-1] + [[float("nan"), 0, 0]], F_CUBE)),
    Case("model_single_triangle", _uses("tri"), "tri.obj: model has 1 face(s)",
         setup=lambda d: _obj(d, "tri", [[0, 0, 0], [.1, 0, 0], [0, .1, 0]], [[0, 1, 2]])),
    Case("model_not_a_model", _uses("junk"), "junk.obj: model has no faces",
         setup=lambda d: _junk(d, "models/junk/junk.obj")),
    # --- textures --------------------------------------------------------------------------
    Case("texture_missing", _uses("boxm"), "boxm.obj: texture boxm.png (map_Kd in boxm.mtl) is missing",
         setup=lambda d: _textured(d, "boxm", None)),
    Case("texture_corrupt", _uses("boxc"), "boxc.obj: texture boxc.png (map_Kd in boxc.mtl) cannot be read",
         setup=lambda d: _textured(d, "boxc", b"\x89PNG\r\n\x1a\n" + bytes(200))),
    Case("material_file_missing", _uses("nomtl"), "nomtl.obj: material file nomtl.mtl (mtllib) is missing",
         setup=lambda d: _obj(d, "nomtl", V_CUBE, F_CUBE, header="mtllib nomtl.mtl\n")),
    Case("library_model_corrupt_with_model_info", _uses("mustard", lib=True),
         "asset 'mustard': ", setup=lambda d: _library(d, "mustard\n", {"mustard": lambda p: _copy_mustard(p, True)})),
    Case("library_texture_missing", _uses("mustard", lib=True), "(map_Kd in mustard.mtl) is missing",
         setup=lambda d: (_library(d, "mustard\n", {"mustard": _copy_mustard}),
                          [p.unlink() for p in (d / "lib" / "objects" / "mustard").glob("*.png")])),
    Case("user_textured_model_proceeds", _uses("boxok"), proceed=True,
         setup=lambda d: _textured(d, "boxok", (REPO / "assets" / "textures" / "floor_0.png").read_bytes())),
    # --- names that are paths -----------------------------------------------------------------
    Case("class_name_is_a_path", _uses("mustard", lib=True), "line 2: invalid object name '../../evil'",
         setup=lambda d: _library(d, "mustard\n../../evil\n", {"mustard": _copy_mustard})),
    Case("class_name_with_control_character", _uses("mustard", lib=True), "invalid object name 'bad\\x07name'",
         setup=lambda d: _library(d, "mustard\nbad\x07name\n", {"mustard": _copy_mustard})),
    Case("class_name_with_a_comma", _uses("mustard", lib=True), "line 2: invalid object name 'mus,tard'",
         setup=lambda d: _library(d, "mustard\nmus,tard\n", {"mustard": _copy_mustard})),
    Case("model_file_name_hidden", _uses("x"), "invalid object name '.hidden'",
         setup=lambda d: (_obj(d, "x", V_CUBE, F_CUBE), _obj(d, ".hidden", V_CUBE, F_CUBE))),
]



# --- the files a spec leads to: special files, huge declared sizes, references out of the model's
# folder, confinement (one family: every reader x every hostile target) ---------------------------
KINECT = "azure_kinect_nfov_unbinned"


def _calibration(value: str):
    return lambda d: {"sensor": {"name": KINECT, "params": {"calibration_file": value.format(d=d)}}}


def _fifo(rel: str):
    def make(d: Path) -> None:
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        os.mkfifo(d / rel)
    return make


def _png_declaring(chunk_bytes: int) -> bytes:
    import struct
    import zlib
    ihdr = struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0)
    head = b"\x89PNG\r\n\x1a\n" + struct.pack(">I", 13) + b"IHDR" + ihdr + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    return head + struct.pack(">I", chunk_bytes) + b"IDAT" + bytes(40)


def _mtl_naming(name: str, ref: str, make=None):
    """A textured cube whose MTL names ``ref`` (formatted with the case folder as {d})."""
    def setup(d: Path) -> None:
        p = _obj(d, name, V_CUBE, F_CUBE, header=f"mtllib {name}.mtl\nusemtl m\n")
        (p.parent / f"{name}.mtl").write_text(f"newmtl m\nKd 1 1 1\nmap_Kd {ref.format(d=d)}\n")
        outside = d / "outside"
        outside.mkdir(exist_ok=True)
        (outside / "secret.png").write_bytes((REPO / "assets" / "textures" / "floor_0.png").read_bytes())
        if make is not None:
            make(d, p.parent)
    return setup


def _model_info(text: str):
    def write(p: Path) -> None:
        _copy_mustard(p)
        (p / "model_info.json").write_text(text)
    return lambda d: _library(d, "mustard\n", {"mustard": write})


CASES += [
    Case("calibration_dev_zero", _calibration("/dev/zero"),
         "sensor.params.calibration_file: /dev/zero is not a regular file"),
    Case("calibration_fifo", _calibration("{d}/cal.json"), "cal.json is not a regular file", setup=_fifo("cal.json")),
    Case("calibration_a_folder", _calibration("{d}"), "is a folder, not a file"),
    Case("calibration_passwd", _calibration("/etc/passwd"), "/etc/passwd: not an Azure Kinect calibration"),
    Case("calibration_binary", _calibration("{d}/junk.json"), "junk.json is not a text file", setup=lambda d: _junk(d, "junk.json")),
    Case("calibration_nan", _calibration("{d}/nan.json"), "nan.json: non-finite numbers",
         setup=lambda d: (d / "nan.json").write_text(json.dumps({"CalibrationInformation": {"Cameras": [
             {"Location": loc, "Intrinsics": {"ModelParameters": [float("nan")] * 14},
              "Rt": {"Rotation": [1, 0, 0, 0, 1, 0, 0, 0, 1], "Translation": [0, 0, 0]}}
             for loc in ("CALIBRATION_CameraLocationD0", "CALIBRATION_CameraLocationPV0")]}}))),
    Case("calibration_outside_the_read_roots", _calibration("{d}/outside/cal.json"),
         "is outside the server's asset roots", env={"SYNTH_READ_ROOTS": "/nonexistent-root"},
         setup=lambda d: (d / "outside").mkdir()),
    Case("params_file_is_dev_zero", {"sensor": {"name": KINECT, "params_file": "/dev/zero"}},
         "sensor.params_file: /dev/zero is not a regular file"),
    Case("texture_png_declares_2gb_chunk", _uses("bigchunk"), "bigchunk.png: PNG chunk b'IDAT' at byte 33 declares",
         setup=lambda d: _textured(d, "bigchunk", _png_declaring(2 ** 31))),
    Case("texture_png_declares_a_gigapixel", _uses("gigapx"), "PNG declares 100000 x 100000 pixels",
         setup=lambda d: _textured(d, "gigapx", _png_declaring(10)[:16] + (100000).to_bytes(4, "big") * 2
                                   + _png_declaring(10)[24:])),
    Case("texture_is_a_fifo", _uses("fifotex"), "fifotex.png is not a regular file",
         setup=lambda d: (_textured(d, "fifotex", None), os.mkfifo(d / "models" / "fifotex" / "fifotex.png"))),
    Case("texture_absolute_path_outside", _uses("abstex"), "secret.png' is not a path inside the model's folder",
         setup=_mtl_naming("abstex", "{d}/outside/secret.png")),
    Case("texture_dotdot_path", _uses("dottex"), "'../../outside/secret.png' is not a path inside the model's folder",
         setup=_mtl_naming("dottex", "../../outside/secret.png")),
    Case("texture_symlink_out", _uses("linktex"), "'link.png' resolves (through a symlink) outside the model's folder",
         setup=_mtl_naming("linktex", "link.png", lambda d, f: os.symlink(d / "outside" / "secret.png", f / "link.png"))),
    Case("material_file_absolute", _uses("absmtl"), "is not a path inside the model's folder",
         setup=lambda d: (_mtl_naming("absmtl", "x.png")(d), (d / "models" / "absmtl" / "absmtl.obj").write_text(
             (d / "models" / "absmtl" / "absmtl.obj").read_text().replace("mtllib absmtl.mtl",
                                                                             f"mtllib {d}/models/absmtl/absmtl.mtl")))),
    Case("model_is_a_symlink_out_of_the_read_roots", lambda d: {"asset_folders": [str(d / "models")],
                                                                "objects": [{"assets": ["linked"], "count": 1}]},
         "linked.obj' is outside the server's asset roots", env={"SYNTH_READ_ROOTS": "{d}/models" + os.pathsep + str(REPO / "assets")},
         setup=lambda d: (_obj(d, "real", V_CUBE, F_CUBE, folder="elsewhere"), (d / "models" / "linked").mkdir(parents=True),
                          os.symlink(d / "elsewhere" / "real" / "real.obj", d / "models" / "linked" / "linked.obj"))),
    Case("model_info_not_json", _uses("mustard", lib=True), "model_info.json: not valid JSON",
         setup=_model_info("{not json")),
    Case("model_info_diameter_a_string", _uses("mustard", lib=True),
         "model_info.json: diameter: expected a finite number, got 'big'", setup=_model_info('{"diameter": "big"}')),
    Case("model_info_a_list", _uses("mustard", lib=True), "model_info.json: must hold a JSON object",
         setup=_model_info("[1, 2]")),
    Case("model_info_bad_pose", _uses("mustard", lib=True), "model_info.json: stable_poses:",
         setup=_model_info('{"diameter": 0.2, "extents": [0.1, 0.1, 0.2], "stable_poses": [{"T": [1, 2]}]}')),
    Case("classes_txt_is_binary", _uses("mustard", lib=True), "classes.txt",
         setup=lambda d: (_library(d, "mustard\n", {"mustard": _copy_mustard}),
                          (d / "lib" / "classes.txt").write_bytes(bytes(range(256))))),
    Case("background_texture_is_a_fifo", lambda d: {"background": {"textures": [str(d / "tex")]}},
         "background.textures[0]: ", setup=_fifo("tex/wall.png")),
]

# --- work that follows from a small input: bounded before it starts -------------------------------
CASES += [
    Case("grid_sweep_a_million_variants", {"sweep": {
        "lighting.intensity": [0.5 + i / 100 for i in range(100)],
        "materials.hue_jitter": [i / 1000 for i in range(100)],
        "camera_motion.look_jitter": [i / 1000 for i in range(100)]}},
         "a grid of 100 x 100 x 100 = 1000000 variants; at most 1000"),
    Case("grid_sweep_mode_grid_too_big", {"sweep": {"mode": "grid", "axes": {
        "lighting.intensity": [0.5 + i / 100 for i in range(50)], "materials.hue_jitter": [i / 1000 for i in range(50)]}}},
         "a grid of 50 x 50 = 2500 variants"),
    Case("scenes_yes", "version: 1\ndataset: {name: c, scenes: yes, frames_per_scene: 1}\n",
         "dataset.scenes: input should be a valid integer, unable to parse string as an integer, got 'YAML boolean True'"),
    Case("resolution_booleans", {"camera": {"resolution": [True, 64]}}, "camera.resolution[0]: input should be"),
    Case("assets_a_yaml_set", "version: 1\nobjects: [{assets: !!set {mustard, tomato_can}, count: 1}]\n",
         "line 2: a YAML set has no order (its iteration depends on PYTHONHASHSEED)"),
    Case("spec_holds_a_nul_byte", "version: 1\ndataset: {name: \"c\x00\"}\n",
         "case.yaml is not a text file (it holds NUL bytes)"),
    Case("spec_holds_a_control_character", "version: 1\ndataset: {name: \"c\x07\"}\n",
         "character '\\x07' at position 29: control characters are not allowed in YAML"),
    Case("crowded_placement", {"objects": [{"assets": "all", "count": 10}],
                               "placement": {"mode": "tabletop", "spread": 0.01, "max_tries": 100000}},
         "placement.spread: 10 objects need at least"),
]

def _asset_id(name: str) -> int:
    from synth.assets import AssetLibrary
    return next(a.id for a in AssetLibrary.load(None) if a.name == name)


def _write(case: Case, d: Path) -> Path:
    if case.setup is not None:
        case.setup(d)
    spec = case.spec(d) if callable(case.spec) else case.spec
    text = spec if isinstance(spec, str) else yaml.safe_dump(merge(TINY, spec), sort_keys=False)
    path = d / "case.yaml"
    path.write_text(text)
    return path


def _drive(cmds: list[list[str]], cwd: Path, env: dict | None = None) -> list[dict]:
    p = subprocess.run([sys.executable, str(REPO / "tests" / "corpus_driver.py"), json.dumps(cmds)], cwd=cwd,
                       capture_output=True, text=True, timeout=300,
                       env={**os.environ, "PYTHONPATH": str(REPO), **(env or {})})
    assert p.returncode == 0, p.stderr[-3000:]
    return [json.loads(line) for line in p.stdout.splitlines() if line.startswith("{")]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_bad_input_corpus(tmp_path, case):
    spec = _write(case, tmp_path)
    out = tmp_path / "out"
    v, g = _drive([["validate", str(spec)],
                   ["generate", str(spec), "--out", str(out), "--frames", "1", "--workers", "1", "--quiet",
                    *case.args]], tmp_path, {k: v.format(d=tmp_path) for k, v in case.env.items()})
    for r in (v, g):
        assert "Traceback" not in r["stderr"], r["stderr"]
        assert r["seconds"] < MAX_SECONDS and r["rss_mb"] < MAX_MB, (r["argv"][0], r["seconds"], r["rss_mb"])
    if case.proceed:
        assert v["rc"] == 0 and g["rc"] == 0, (v["stderr"], g["stderr"])
        if case.id == "workers_capped_to_what_fits":
            assert "running 1 worker(s)" in g["stderr"], g["stderr"]
        c = _drive([["check", str(out), "--min-pixels", "20"]], tmp_path)[0]
        assert c["rc"] == 0, c["stdout"] + c["stderr"]
        return
    lines = [r["stderr"].strip().splitlines() for r in (v, g)]
    assert v["rc"] == 2 and g["rc"] == 2, (v["rc"], g["rc"], v["stderr"], g["stderr"])
    assert len(lines[0]) == 1 and len(lines[1]) == 1, (v["stderr"], g["stderr"])
    assert lines[0][0].startswith("synth: error: "), lines[0]
    assert case.message in lines[0][0], lines[0][0]
    assert lines[0] == lines[1], "validate and generate disagree"     # the same line from both
    assert not out.exists(), sorted(p.name for p in out.rglob("*"))


# --- command-line inputs (no spec field involved): one line, exit 2, no traceback -----------------
def _run_record(content: bytes):
    def setup(d: Path) -> None:
        (d / "out").mkdir()
        (d / "out" / "synth_run.json").write_bytes(content)
    return setup


CLI_CASES = [
    ("run_record_is_a_list", _run_record(b"[1, 2]\n"), ["generate", "{spec}", "--out", "{d}/out"],
     "synth_run.json: unreadable run record"),
    ("run_record_is_binary", _run_record(bytes(range(256))), ["generate", "{spec}", "--out", "{d}/out"],
     "synth_run.json: unreadable run record"),
    ("out_is_a_file", lambda d: (d / "out").write_text("x"), ["generate", "{spec}", "--out", "{d}/out"],
     "output path exists and is not a folder"),
    ("out_on_a_read_only_filesystem", None, ["generate", "{spec}", "--out", "/sys/synth-corpus-out"],
     "/sys/synth-corpus-out: cannot write"),
    ("schema_out_is_a_folder", lambda d: (d / "out").mkdir(), ["schema", "--out", "{d}/out"],
     "--out: {d}/out is a folder"),
    ("schema_out_in_a_missing_folder", None, ["schema", "--out", "{d}/nope/schema.json"],
     "--out: folder {d}/nope does not exist"),
    ("preview_zero_frames", None, ["preview", "{spec}", "--out", "{d}/p.png", "--frames", "0"],
     "--frames: must lie in 1..100, got 0"),
    ("preview_out_in_a_missing_folder", None, ["preview", "{spec}", "--out", "{d}/nope/p.png"],
     "--out: folder {d}/nope does not exist"),
    ("ray_address_where_nothing_listens", None, ["generate", "{spec}", "--out", "{d}/out", "--executor", "ray",
                                                 "--address", "127.0.0.1:1"],
     "--address 127.0.0.1:1: no Ray cluster answers there"),
    ("repair_a_single_triangle", lambda d: _obj(d, "tri", [[0, 0, 0], [.1, 0, 0], [0, .1, 0]], [[0, 1, 2]]),
     ["repair", "{d}/models/tri/tri.obj", "--out", "{d}/repaired"], "tri.obj: faces: only 1 face"),
]


@pytest.mark.parametrize("cid,setup,argv,message", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_bad_cli_input(tmp_path, cid, setup, argv, message):
    spec = _write(Case(cid), tmp_path)
    if setup is not None:
        setup(tmp_path)
    before = sorted((p.relative_to(tmp_path), p.stat().st_size) for p in tmp_path.rglob("*"))
    r = _drive([[a.format(spec=spec, d=tmp_path) for a in argv + (["--quiet"] if argv[0] == "generate" else [])]],
               tmp_path)[0]
    assert r["rc"] == 2 and "Traceback" not in r["stderr"], r["stderr"]
    lines = r["stderr"].strip().splitlines()
    assert len(lines) == 1 and message.format(d=tmp_path) in lines[0], lines
    assert sorted((p.relative_to(tmp_path), p.stat().st_size) for p in tmp_path.rglob("*")) == before


def test_a_failed_start_leaves_a_reusable_folder(tmp_path):
    """A run that wrote no frame (here every frame fails) leaves only its start; a corrected,
    different spec then takes the folder over instead of refusing it as another spec's output."""
    first = _write(Case("first", {"dataset": {"seed": 1}}), tmp_path)
    out = tmp_path / "out"
    r = _drive([["generate", str(first), "--out", str(out), "--quiet", "--workers", "1", "--max-attempts", "1"]],
               tmp_path, {"SYNTH_INJECT_FAULT": "0:0"})[0]
    assert r["rc"] != 0 and not list(out.rglob("*_meta.json")) and (out / "synth_run.json").is_file(), r
    second = tmp_path / "second.yaml"
    second.write_text(yaml.safe_dump(merge(TINY, {"dataset": {"seed": 2}})))
    r = _drive([["generate", str(second), "--out", str(out), "--quiet", "--workers", "1"]], tmp_path)[0]
    assert r["rc"] == 0, r["stderr"]
    assert json.loads((out / "synth_run.json").read_text())["spec_json"]["dataset"]["seed"] == 2
    assert len(list(out.rglob("*_meta.json"))) == 1
    (out / "extra.txt").write_text("a user's file")            # a folder with frames is never taken over
    r = _drive([["generate", str(first), "--out", str(out), "--quiet", "--workers", "1"]], tmp_path)[0]
    assert r["rc"] == 2 and "holds the output of a different spec" in r["stderr"], r["stderr"]
