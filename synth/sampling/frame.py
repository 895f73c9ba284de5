"""From a validated spec to concrete frames: :class:`FrameSampler` ``(scene, frame) -> FrameScene``.

What is drawn per scene (from the scene's generators): the background, the lights, the
object materials, the tabletop assortment, the orbit. What is drawn per frame (from the
frame's generators): the camera view and, in ``free`` mode, the objects and their poses.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from synth.assets import AssetLibrary
from synth.errors import SynthError
from synth.geometry import invert, look_at, transform_points
from synth.sampling.background import environment_maps, sample_background, texture_pools
from synth.sampling.lights import sample_lights
from synth.sampling.placement import (Placed, check_room, choose_assets, place_free, place_tabletop, reflectivity_overrides,
                                      resolve_groups)
from synth.sampling.physics import SimulationReport, check_physics, container_surfaces, physics_support, simulate
from synth.sampling.rng import frame_rng, scene_rng, uniform
from synth.sampling.views import orbit_view, random_view
from synth.scene import Environment, FrameScene, Light, Material, ObjectInstance, Surface
from synth.camera import CAMERA_PRESETS, CameraModel
from synth.spec.schema import Camera, Spec

FREE_CAMERA_HEIGHT = 1.2   # the free-mode reference camera stands this high above the floor
FREE_KINDS = ("single", "apart", "cluttered")


def camera_from_spec(c: Camera) -> CameraModel:
    if c.preset == "custom":
        w, h = c.resolution
        return CameraModel(w, h, c.fx, c.fy, c.cx, c.cy, tuple(c.distortion or ()))
    cam = CameraModel(**CAMERA_PRESETS[c.preset])
    if c.resolution is not None and tuple(c.resolution) != (cam.width, cam.height):
        cam = cam.resized(*c.resolution)
    over = {k: getattr(c, k) for k in ("fx", "fy", "cx", "cy") if getattr(c, k) is not None}
    if over or c.distortion is not None:
        d = cam.__dict__ | over
        if c.distortion is not None:
            d["distortion"] = tuple(c.distortion)
        cam = CameraModel(**d)
    return cam


@dataclass(frozen=True)
class SceneSetup:
    surfaces: tuple[Surface, ...]
    environment: Environment
    lights: tuple[Light, ...]
    preset: str
    materials: dict[int, Material]
    placed: tuple[Placed, ...]          # tabletop: the static assortment; free: empty
    target: np.ndarray                  # what the cameras look at (world)
    T_world_ref: np.ndarray             # free mode's reference (fixed) camera
    simulation: SimulationReport | None = None      # physics: what the drop did


def asset_reflectivity(asset) -> float:
    """An asset's 850 nm reflectivity from its model_info.json (``reflectivity_ir``, 0..1)."""
    v = asset.info.extra.get("reflectivity_ir")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 <= v <= 1.0:
        where = asset.mesh_path.parent / "model_info.json"
        raise SynthError(f"{where}: reflectivity_ir: must be a number in [0, 1], got {v!r}")
    return float(v)


class FrameSampler:
    """Deterministic ``(scene, frame) -> FrameScene`` for one spec."""

    def __init__(self, spec: Spec, library: AssetLibrary, name: str = "spec"):
        self.spec = spec
        self.name = name
        self.library = library
        self.camera = camera_from_spec(spec.camera)
        self.groups = resolve_groups(spec, library, name)
        check_room(spec, self.groups, name)
        check_physics(spec, name)
        self.reflectivity = reflectivity_overrides(spec, self.groups, name)
        for a in library:
            if a.info.extra.get("reflectivity_ir") is not None:
                asset_reflectivity(a)                        # a bad model_info value fails at load
        self.pools = texture_pools(spec.background, name)
        self.envs = environment_maps(spec.background, name)
        self._cache: tuple[int, SceneSetup] | None = None

    @property
    def seed(self) -> int:
        return self.spec.dataset.seed

    def scene(self, s: int) -> SceneSetup:
        if self._cache is not None and self._cache[0] == s:
            return self._cache[1]
        spec = self.spec
        r_look = scene_rng(self.seed, s, "appearance")
        preset, lights, ambient = sample_lights(spec.lighting, r_look)
        mode = spec.placement.mode
        tabletop = mode == "tabletop"
        on_floor = mode == "physics" and spec.placement.support == "floor"
        floor_z = -(spec.background.table.height if spec.background.table else 0.75) if tabletop \
            else -FREE_CAMERA_HEIGHT
        if mode == "physics":
            floor_z = 0.0 if on_floor or spec.background.table is None else -spec.background.table.height
        T_ref = look_at(np.zeros(3), np.array([0.0, 1.0, 0.0]))
        centre = np.zeros(3) if mode != "free" else \
            transform_points(T_ref, np.asarray(spec.placement.volume.center)[None])[0]
        surfaces, env, table_xy = sample_background(spec.background, self.pools, self.envs,
                                                    tabletop or (mode == "physics" and not on_floor), floor_z,
                                                    centre[:2], r_look)
        env = Environment(env.image, env.rotation, env.strength, ambient)
        m = spec.materials
        materials = {}
        for a in self.library:
            materials[a.id] = Material(roughness=uniform(r_look, m.roughness), specular=uniform(r_look, m.specular),
                                       hue_shift=float(r_look.uniform(-m.hue_jitter, m.hue_jitter)),
                                       value_scale=uniform(r_look, m.value))
        for aid, refl in sorted(self.reflectivity.items()):       # drawn after the rest: specs without it are unchanged
            materials[aid] = dataclasses.replace(materials[aid], reflectivity_ir=uniform(r_look, refl))
        for a in self.library:          # the asset's own 850 nm value (model_info.json), unless a group sets one
            if a.id not in self.reflectivity and a.info.extra.get("reflectivity_ir") is not None:
                materials[a.id] = dataclasses.replace(materials[a.id], reflectivity_ir=asset_reflectivity(a))
        bg_refl = spec.background.reflectivity_ir      # drawn last: specs without it are unchanged
        if any(getattr(bg_refl, k) is not None for k in ("table", "floor", "walls")):
            values = {k: uniform(r_look, getattr(bg_refl, k)) for k in ("table", "floor", "walls")
                      if getattr(bg_refl, k) is not None}
            surfaces = tuple(
                dataclasses.replace(sf, material=dataclasses.replace(sf.material, reflectivity_ir=values[kind]))
                if (kind := "walls" if sf.name.startswith("wall") else sf.name) in values else sf
                for sf in surfaces)
        placed: tuple[Placed, ...] = ()
        target = centre
        if tabletop:
            r_place = scene_rng(self.seed, s, "placement")
            assets = choose_assets(self.groups, r_place)
            if table_xy is None:          # no table: the objects stand on the floor
                table_xy = (2.0, 2.0)
            placed = tuple(place_tabletop(assets, spec.placement, table_xy, r_place))
            if placed:
                target = np.mean([p.T_world_obj[:3, 3] for p in placed], axis=0)
        report = None
        if mode == "physics":
            r_place = scene_rng(self.seed, s, "placement")
            assets = choose_assets(self.groups, r_place)
            support = physics_support(spec, table_xy)
            if support.container is not None:
                surfaces = surfaces + container_surfaces(support, spec.placement.container.texture)
            placed_list, report = simulate(assets, spec.placement, support, r_place, f"{self.name}: scene {s}")
            placed = tuple(placed_list)
            target = np.mean([p.T_world_obj[:3, 3] for p in placed], axis=0)
        setup = SceneSetup(surfaces, env, lights, preset, materials, placed, target, T_ref, report)
        self._cache = (s, setup)
        return setup

    def frame(self, s: int, f: int) -> FrameScene:
        spec = self.spec
        setup = self.scene(s)
        placed = setup.placed
        if spec.placement.mode == "free":
            r = frame_rng(self.seed, s, f, "placement")
            p = spec.placement.mix
            w = np.array([p.single, p.apart, p.cluttered])
            kind = FREE_KINDS[int(r.choice(3, p=w / w.sum()))]
            assets = choose_assets(self.groups, r)
            placed = tuple(place_free(assets, spec.placement, setup.T_world_ref, kind, r))
        motion = spec.camera_motion
        T_cam_next = None
        if motion.mode == "fixed":
            T_wc = setup.T_world_ref if spec.placement.mode == "free" else \
                random_view(motion, setup.target, scene_rng(self.seed, s, "camera"))
        elif motion.mode == "random_views":
            T_wc = random_view(motion, setup.target, frame_rng(self.seed, s, f, "camera"))
        else:
            n = spec.dataset.frames_per_scene
            T_wc = orbit_view(motion, setup.target, f, n, scene_rng(self.seed, s, "camera"))
            T_next = orbit_view(motion, setup.target, f + 1, n, scene_rng(self.seed, s, "camera"))
            T_cam_next = invert(T_wc) @ T_next
        objects = tuple(
            ObjectInstance(i + 1, p.asset.id, p.asset.name, p.asset.mesh_path, p.T_world_obj,
                           scale=p.asset.scale, material=setup.materials[p.asset.id])
            for i, p in enumerate(placed))
        return FrameScene(s, f, self.seed, self.camera, T_wc, objects, setup.surfaces, setup.lights,
                          setup.environment, setup.preset, T_cam_next=T_cam_next)
