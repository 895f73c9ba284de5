"""Blender backend, scene building: the one-time scene (render settings, compositor node graph,
truth material, camera, lights) and the per-frame sync of objects, surfaces, materials, world
and camera, with the LRU caches of meshes, textures and environment maps (evicted entries are
deleted with their images, so memory stays flat over long runs)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from synth.assets.images import environment_ldr, load_hdr, load_texture
from synth.assets.mesh import MeshData, load_mesh
from synth.render.base import hue_matrix
from synth.render.blender_device import _cpu_threads
from synth.scene import DEFAULT_IR_CURVE, FrameScene, IRCurve, Material
from synth.camera import CameraModel

# OpenCV camera axes (x right, y down, z forward) -> Blender camera axes (x right, y up, -z forward)
CV_TO_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
SENSOR_WIDTH_MM = 36.0
MAX_MESHES = 32          # cached object meshes (LRU); evicted ones are deleted with their images
MAX_TEXTURES = 16        # cached surface textures
MAX_ENVIRONMENTS = 4     # cached environment maps


class BlenderScene:
    """The warm Blender scene of one :class:`~synth.render.blender.BlenderRenderer` (a mixin:
    the renderer holds ``bpy``, ``scene``, ``opts`` and the caches)."""

    # --- one-time scene set-up ---------------------------------------------------------------
    def _setup_scene(self):
        bpy, sc, o = self.bpy, self.scene, self.opts
        sc.render.engine = "CYCLES"
        cy = sc.cycles
        cy.samples = o.samples
        cy.use_adaptive_sampling = o.adaptive_threshold > 0
        cy.adaptive_threshold = max(o.adaptive_threshold, 1e-4)
        cy.adaptive_min_samples = min(o.adaptive_min_samples, o.samples)
        cy.max_bounces = o.max_bounces
        cy.diffuse_bounces = min(o.diffuse_bounces, o.max_bounces)
        cy.glossy_bounces = min(o.glossy_bounces, o.max_bounces)
        cy.transmission_bounces = min(2, o.max_bounces)
        cy.transparent_max_bounces = 2
        cy.volume_bounces = 0
        cy.caustics_reflective = cy.caustics_refractive = False
        cy.blur_glossy = 1.0
        cy.sample_clamp_direct = 0.0
        cy.sample_clamp_indirect = o.clamp_indirect
        cy.use_light_tree = o.light_tree
        cy.pixel_filter_type = "BLACKMAN_HARRIS"
        cy.filter_width = o.filter_width
        cy.use_denoising = o.denoise
        cy.denoiser = "OPENIMAGEDENOISE"
        cy.denoising_quality = o.denoiser_quality.upper()
        cy.denoising_prefilter = o.denoiser_prefilter.upper()
        cy.denoising_input_passes = "RGB_ALBEDO_NORMAL" if o.denoiser_prefilter != "none" else "RGB_ALBEDO"
        cy.texture_limit_render = o.texture_limit
        sc.render.use_simplify = o.texture_limit != "OFF"
        sc.render.use_persistent_data = True
        sc.render.use_compositing = True
        sc.render.use_sequencer = False
        sc.render.film_transparent = False
        # the pipeline gives each of several worker processes a thread budget (LP_NUM_THREADS,
        # also llvmpipe's); honour it so N workers x Cycles threads do not oversubscribe the CPU
        if os.environ.get("SYNTH_RENDER_THREADS") or os.environ.get("LP_NUM_THREADS"):
            sc.render.threads_mode = "FIXED"
            sc.render.threads = _cpu_threads()
        else:
            sc.render.threads_mode = "AUTO"
        sc.render.resolution_percentage = 100
        try:
            cy.use_auto_tile = True
            cy.tile_size = 2048
        except AttributeError:
            pass
        # linear, no look: we encode sRGB ourselves from the EXR (the raster's transfer function)
        sc.display_settings.display_device = "sRGB"
        sc.view_settings.view_transform = "Standard"
        sc.view_settings.look = "None"
        sc.view_settings.exposure = 0.0
        sc.view_settings.gamma = 1.0
        sc.sequencer_colorspace_settings.name = "sRGB"

        vl = sc.view_layers[0]
        vl.use_pass_combined = True
        vl.use_pass_z = True
        vl.use_pass_object_index = True
        vl.use_pass_normal = True
        self._aov = vl.aovs.add()
        self._aov.name = "ir"
        self._aov.type = "VALUE"

        # camera
        cam_data = bpy.data.cameras.new("synth_cam")
        cam_data.sensor_fit = "HORIZONTAL"
        cam_data.sensor_width = SENSOR_WIDTH_MM
        self.cam = bpy.data.objects.new("synth_cam", cam_data)
        sc.collection.objects.link(self.cam)
        sc.camera = self.cam

        # world: HDR for lighting and reflections, the raster backend's LDR tone map for camera rays
        world = bpy.data.worlds.new("synth_world")
        sc.world = world
        world.use_nodes = True
        nt = world.node_tree
        nt.nodes.clear()
        tc = nt.nodes.new("ShaderNodeTexCoord")
        mp = nt.nodes.new("ShaderNodeMapping")
        self._env_hdr = nt.nodes.new("ShaderNodeTexEnvironment")
        self._env_ldr = nt.nodes.new("ShaderNodeTexEnvironment")
        bg_light = nt.nodes.new("ShaderNodeBackground")
        bg_cam = nt.nodes.new("ShaderNodeBackground")
        lp = nt.nodes.new("ShaderNodeLightPath")
        mix = nt.nodes.new("ShaderNodeMixShader")
        out = nt.nodes.new("ShaderNodeOutputWorld")
        nt.links.new(tc.outputs["Generated"], mp.inputs["Vector"])
        for env in (self._env_hdr, self._env_ldr):
            nt.links.new(mp.outputs["Vector"], env.inputs["Vector"])
        nt.links.new(self._env_hdr.outputs["Color"], bg_light.inputs["Color"])
        nt.links.new(self._env_ldr.outputs["Color"], bg_cam.inputs["Color"])
        nt.links.new(lp.outputs["Is Camera Ray"], mix.inputs["Fac"])
        nt.links.new(bg_light.outputs["Background"], mix.inputs[1])
        nt.links.new(bg_cam.outputs["Background"], mix.inputs[2])
        nt.links.new(mix.outputs["Shader"], out.inputs["Surface"])
        self._env_map, self._bg_light, self._bg_cam = mp, bg_light, bg_cam
        world.cycles.sampling_method = "AUTOMATIC"
        self._env_key = "unset"
        self._white = None

        # shared unit quad for surfaces
        me = bpy.data.meshes.new("synth_quad")
        me.from_pydata([(-.5, -.5, 0), (.5, -.5, 0), (.5, .5, 0), (-.5, .5, 0)], [], [(0, 1, 2, 3)])
        uv = me.uv_layers.new(name="UVMap")
        uv.data.foreach_set("uv", [0, 0, 1, 0, 1, 1, 0, 1])
        me.update()
        self._quad = me

        # truth renders shade nothing: an emission override skips all light sampling
        m = bpy.data.materials.new("synth_truth")
        m.use_nodes = True
        m.node_tree.nodes.clear()
        em = m.node_tree.nodes.new("ShaderNodeEmission")
        mo = m.node_tree.nodes.new("ShaderNodeOutputMaterial")
        m.node_tree.links.new(em.outputs["Emission"], mo.inputs["Surface"])
        self._truth_material = m
        self._view_layer = vl

        # compositor: one multilayer EXR for the beauty image, one for the truth passes
        sc.use_nodes = True
        ct = sc.node_tree
        ct.nodes.clear()
        rl = ct.nodes.new("CompositorNodeRLayers")
        rl.layer = vl.name

        def file_out(name, sockets, depth):
            n = ct.nodes.new("CompositorNodeOutputFile")
            n.name = name
            n.format.file_format = "OPEN_EXR_MULTILAYER"
            n.format.color_depth = depth
            n.format.exr_codec = "NONE"
            n.base_path = str(self.tmp / name)
            n.layer_slots.clear()
            for sock, layer in sockets:
                n.layer_slots.new(layer)
                ct.links.new(rl.outputs[sock], n.inputs[layer])
            return n

        self._out_rgb = file_out("rgb", [("Image", "rgb")], "16")
        self._out_gt = file_out("gt", [("Depth", "depth"), ("IndexOB", "index"), ("Normal", "normal"),
                                       ("ir", "ir")], "32")
        # the compositor needs an output to run
        comp = ct.nodes.new("CompositorNodeComposite")
        ct.links.new(rl.outputs["Image"], comp.inputs["Image"])

    # --- assets ------------------------------------------------------------------------------
    def _image_from_array(self, name: str, img: np.ndarray, colorspace: str = "Non-Color"):
        bpy = self.bpy
        h, w = img.shape[:2]
        im = bpy.data.images.new(name, w, h, alpha=False, float_buffer=False)
        im.colorspace_settings.name = colorspace
        rgba = np.ones((h, w, 4), np.float32)
        rgba[..., :3] = img[::-1].astype(np.float32) / 255.0     # Blender rows go bottom-up
        im.pixels.foreach_set(rgba.ravel())
        im.pack()
        return im

    def _material(self, name: str, image, colour, uv_transform: bool, vertex_colours: bool = False):
        """Principled BSDF whose base colour is the raster backend's: hue rotation and value scale
        applied to the sRGB-encoded texture (or vertex colours: the mesh's "Col" attribute, sRGB
        values stored as floats so Cycles interpolates them untouched, as the Non-Color texture's
        texels), clamped, then decoded to linear."""
        bpy = self.bpy
        mat = bpy.data.materials.new(name)
        mat.use_nodes = True
        nt = mat.node_tree
        nt.nodes.clear()
        N = nt.nodes.new
        if image is not None:
            tex = N("ShaderNodeTexImage")
            tex.image = image
            tex.interpolation = "Linear"
            tex.extension = "REPEAT"
            if uv_transform:
                tc = N("ShaderNodeTexCoord")
                mp = N("ShaderNodeMapping")
                mp.name = "uv_map"
                nt.links.new(tc.outputs["UV"], mp.inputs["Vector"])
                nt.links.new(mp.outputs["Vector"], tex.inputs["Vector"])
            src = tex.outputs["Color"]
        elif vertex_colours:
            va = N("ShaderNodeVertexColor")
            va.layer_name = "Col"
            src = va.outputs["Color"]
        else:
            rgb = N("ShaderNodeRGB")
            rgb.outputs[0].default_value = (*colour, 1.0)
            src = rgb.outputs[0]
        comb = N("ShaderNodeCombineXYZ")
        for i, axis in enumerate("XYZ"):
            d = N("ShaderNodeVectorMath")
            d.operation = "DOT_PRODUCT"
            d.name = f"hue{i}"
            nt.links.new(src, d.inputs[0])
            nt.links.new(d.outputs["Value"], comb.inputs[axis])
        lo = N("ShaderNodeVectorMath")
        lo.operation = "MAXIMUM"
        lo.inputs[1].default_value = (0.0, 0.0, 0.0)
        hi = N("ShaderNodeVectorMath")
        hi.operation = "MINIMUM"
        hi.inputs[1].default_value = (1.0, 1.0, 1.0)
        gam = N("ShaderNodeGamma")
        gam.inputs["Gamma"].default_value = 2.2
        nt.links.new(comb.outputs[0], lo.inputs[0])
        nt.links.new(lo.outputs[0], hi.inputs[0])
        nt.links.new(hi.outputs[0], gam.inputs["Color"])
        bsdf = N("ShaderNodeBsdfPrincipled")
        bsdf.name = "bsdf"
        nt.links.new(gam.outputs["Color"], bsdf.inputs["Base Color"])
        out = N("ShaderNodeOutputMaterial")
        nt.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
        # IR reflectivity AOV: the curve of the mean linear albedo, or the material's override
        mean = N("ShaderNodeVectorMath")
        mean.operation = "DOT_PRODUCT"
        mean.inputs[1].default_value = (1 / 3, 1 / 3, 1 / 3)
        nt.links.new(gam.outputs["Color"], mean.inputs[0])
        # the view's visible-albedo -> 850 nm curve (synth.scene.IRCurve; set by _set_material)
        powr = N("ShaderNodeMath")
        powr.operation = "POWER"
        powr.name = "ir_gamma"
        powr.inputs[1].default_value = DEFAULT_IR_CURVE.gamma
        nt.links.new(mean.outputs["Value"], powr.inputs[0])
        curve = N("ShaderNodeMath")
        curve.operation = "MULTIPLY_ADD"
        curve.name = "ir_curve"
        curve.inputs[1].default_value = DEFAULT_IR_CURVE.ceiling - DEFAULT_IR_CURVE.floor
        curve.inputs[2].default_value = DEFAULT_IR_CURVE.floor
        nt.links.new(powr.outputs["Value"], curve.inputs[0])
        ir = N("ShaderNodeMath")
        ir.operation = "MULTIPLY_ADD"
        ir.name = "ir"
        nt.links.new(curve.outputs["Value"], ir.inputs[0])
        aov = N("ShaderNodeOutputAOV")
        aov.aov_name = "ir"
        nt.links.new(ir.outputs["Value"], aov.inputs["Value"])
        # the truth render with the IR AOV switches to an unlit output: no light sampling at all
        em = N("ShaderNodeEmission")       # (a zero emission would be optimised into "no surface")
        truth = N("ShaderNodeOutputMaterial")
        truth.name = "out_truth"
        out.name = "out_beauty"
        nt.links.new(em.outputs["Emission"], truth.inputs["Surface"])
        out.is_active_output, truth.is_active_output = True, False
        mat["synth_key"] = ""
        return mat

    def _set_material(self, mat, m: Material, uv=None, ir_curve: IRCurve = DEFAULT_IR_CURVE):
        key = repr((m, uv, ir_curve))
        if mat["synth_key"] == key:
            return
        nodes = mat.node_tree.nodes
        nodes["ir_gamma"].inputs[1].default_value = float(ir_curve.gamma)
        nodes["ir_curve"].inputs[1].default_value = float(ir_curve.ceiling - ir_curve.floor)
        nodes["ir_curve"].inputs[2].default_value = float(ir_curve.floor)
        H = hue_matrix(m.hue_shift) * m.value_scale
        for i in range(3):
            nodes[f"hue{i}"].inputs[1].default_value = tuple(float(x) for x in H[i])
        b = nodes["bsdf"]
        b.inputs["Roughness"].default_value = float(m.roughness)
        b.inputs["Specular IOR Level"].default_value = float(np.clip(m.specular, 0.0, 1.0))
        b.inputs["Metallic"].default_value = 0.0
        ir = nodes["ir"]
        if m.reflectivity_ir is None:
            ir.inputs[1].default_value, ir.inputs[2].default_value = 1.0, 0.0
        else:
            ir.inputs[1].default_value, ir.inputs[2].default_value = 0.0, float(m.reflectivity_ir)
        if uv is not None and "uv_map" in nodes:
            sx, sy = uv
            mp = nodes["uv_map"]
            mp.inputs["Scale"].default_value = (sx, sy, 1.0)
            mp.inputs["Location"].default_value = (0.0, 0.0, 0.0)   # raster: (u * sx, v * sy), row 0 at v = 1
        mat["synth_key"] = key

    def _build_object(self, path: Path, k: int):
        bpy = self.bpy
        m: MeshData = load_mesh(path)
        name = f"{path.stem}.{k}"
        me = bpy.data.meshes.new(name)
        nv, nf = len(m.vertices), len(m.faces)
        me.vertices.add(nv)
        me.vertices.foreach_set("co", m.vertices.astype(np.float32).ravel())
        me.loops.add(3 * nf)
        me.loops.foreach_set("vertex_index", m.faces.astype(np.int32).ravel())
        me.polygons.add(nf)
        me.polygons.foreach_set("loop_start", np.arange(0, 3 * nf, 3, dtype=np.int32))
        uvl = me.uv_layers.new(name="UVMap")
        uvl.data.foreach_set("uv", m.uv[m.faces.ravel()].astype(np.float32).ravel())
        vcol = m.texture is None and m.vertex_colours is not None
        if vcol:
            ca = me.color_attributes.new(name="Col", type="FLOAT_COLOR", domain="POINT")
            rgba = np.ones((nv, 4), np.float32)
            rgba[:, :3] = m.vertex_colours / 255.0
            ca.data.foreach_set("color", rgba.ravel())
        me.update(calc_edges=True)
        me.shade_smooth()
        me.normals_split_custom_set_from_vertices(m.normals.astype(np.float32))
        image = self._image_from_array(f"tex_{name}", m.texture) if m.texture is not None else None
        mat = self._material(f"mat_{name}", image, m.colour, uv_transform=False, vertex_colours=vcol)
        me.materials.append(mat)
        ob = bpy.data.objects.new(name, me)
        ob.visible_shadow = True
        self.scene.collection.objects.link(ob)
        corners = np.array([[x, y, z] for x in (m.vertices[:, 0].min(), m.vertices[:, 0].max())
                            for y in (m.vertices[:, 1].min(), m.vertices[:, 1].max())
                            for z in (m.vertices[:, 2].min(), m.vertices[:, 2].max())])
        ob["synth_corners"] = corners.ravel().tolist()
        return ob

    def _delete_object(self, ob):
        bpy = self.bpy
        me = ob.data
        mats = [m for m in me.materials if m is not None]
        images = [n.image for m in mats for n in m.node_tree.nodes if n.type == "TEX_IMAGE" and n.image]
        bpy.data.objects.remove(ob, do_unlink=True)
        bpy.data.meshes.remove(me, do_unlink=True)
        for m in mats:
            bpy.data.materials.remove(m, do_unlink=True)
        for im in images:
            bpy.data.images.remove(im, do_unlink=True)

    def _object(self, path: Path, k: int):
        key = (Path(path), k)
        if key in self._meshes:
            self._meshes.move_to_end(key)
        else:
            self._meshes[key] = self._build_object(Path(path), k)
        return self._meshes[key]

    def _surface_texture(self, path: Path):
        if path in self._textures:
            self._textures.move_to_end(path)
            return self._textures[path]
        im = self._image_from_array(f"surf_{Path(path).stem}", load_texture(path))
        self._textures[path] = im
        while len(self._textures) > MAX_TEXTURES:
            _, old = self._textures.popitem(last=False)
            for s in self._surfaces.values():
                n = s.active_material.node_tree.nodes.get("Image Texture")
                if n is not None and n.image == old:
                    n.image = None
            self.bpy.data.images.remove(old, do_unlink=True)
        return im

    def _surface(self, name: str):
        if name not in self._surfaces:
            bpy = self.bpy
            if len(self._quad.materials) == 0:
                self._quad.materials.append(None)     # one slot; each surface links its own material
            ob = bpy.data.objects.new(f"surf_{name}", self._quad)
            mat = self._material(f"mat_surf_{name}", None, (0.6, 0.6, 0.6), uv_transform=True)
            ob.material_slots[0].link = "OBJECT"
            ob.material_slots[0].material = mat
            ob.pass_index = 0
            self.scene.collection.objects.link(ob)
            ob["synth_tex"] = ""
            self._surfaces[name] = ob
        return self._surfaces[name]

    def _surface_texture_material(self, ob, path):
        """Swap the surface material between textured and flat when the texture changes."""
        bpy = self.bpy
        key = str(path) if path else ""
        if ob["synth_tex"] == key:
            return ob.material_slots[0].material
        old = ob.material_slots[0].material
        image = self._surface_texture(path) if path else None
        mat = self._material(f"mat_surf_{ob.name}", image, (0.6, 0.6, 0.6), uv_transform=True)
        ob.material_slots[0].material = mat
        bpy.data.materials.remove(old, do_unlink=True)
        ob["synth_tex"] = key
        return mat

    def _environment(self, env, exposure: float):
        key = (env.image, env.rotation, env.strength, env.ambient, exposure)
        if self._env_key == key:
            return
        bpy = self.bpy
        if env.image is None:
            # an unset image texture reads magenta: use a 1x1 white map (uniform grey sky)
            if self._white is None:
                self._white = self._image_from_array("synth_white", np.full((1, 1, 3), 255, np.uint8))
            self._env_hdr.image = self._env_ldr.image = self._white
            self._bg_light.inputs["Strength"].default_value = float(env.ambient)
            self._bg_cam.inputs["Strength"].default_value = 0.0
        else:
            path = Path(env.image)
            if path in self._envs:
                self._envs.move_to_end(path)
            else:
                ldr_arr, _ = environment_ldr(path)
                ldr = self._image_from_array(f"envldr_{path.stem}", ldr_arr, "sRGB")
                if path.suffix.lower() == ".exr":
                    hdr = bpy.data.images.load(str(path), check_existing=False)
                    hdr.colorspace_settings.name = "Linear Rec.709"
                    mean = load_hdr(path).reshape(-1, 3).mean(0)
                else:                     # a PNG/JPEG backdrop lights the scene as it is
                    hdr = ldr
                    mean = ((ldr_arr.astype(np.float32) / 255.0) ** 2.2).reshape(-1, 3).mean(0)
                self._envs[path] = (hdr, ldr, float(max(mean.max(), 1e-6)))
                while len(self._envs) > MAX_ENVIRONMENTS:
                    _, (h0, l0, _) = self._envs.popitem(last=False)
                    for n in (self._env_hdr, self._env_ldr):
                        if n.image in (h0, l0):
                            n.image = None
                    for im in {h0.name: h0, l0.name: l0}.values():
                        bpy.data.images.remove(im, do_unlink=True)
            hdr, ldr, peak_mean = self._envs[path]
            self._env_hdr.image, self._env_ldr.image = hdr, ldr
            # raster: ambient * albedo * (map mean / its max channel); a uniform sky of radiance L
            # lights a diffuse surface to albedo * L, so scale the map to mean = ambient / max
            self._bg_light.inputs["Strength"].default_value = float(env.ambient / peak_mean)
            # raster shows clamp(ldr * strength * exposure); exposure is applied to the whole image
            self._bg_cam.inputs["Strength"].default_value = float(env.strength)
        self._env_map.inputs["Rotation"].default_value = (0.0, 0.0, -float(env.rotation))
        self._env_key = key

    def _lights(self, lights):
        bpy = self.bpy
        while len(self._suns) < len(lights):
            ld = bpy.data.lights.new(f"sun{len(self._suns)}", "SUN")
            ob = bpy.data.objects.new(ld.name, ld)
            self.scene.collection.objects.link(ob)
            self._suns.append(ob)
        for i, ob in enumerate(self._suns):
            on = i < len(lights)
            if ob.hide_render == on:
                ob.hide_render = not on
            if not on:
                continue
            L = lights[i]
            d = np.asarray(L.direction, float)
            d /= max(np.linalg.norm(d), 1e-12)
            z = -d                                    # the lamp shines along its local -Z
            a = np.array([1.0, 0, 0]) if abs(z[0]) < 0.9 else np.array([0, 1.0, 0])
            x = np.cross(a, z)
            x /= np.linalg.norm(x)
            y = np.cross(z, x)
            M = np.eye(4)
            M[:3, :3] = np.stack([x, y, z], 1)
            ob.matrix_world = _matrix(M)
            ob.data.color = tuple(float(c) for c in L.colour)
            # raster: colour * intensity * n.l * albedo; a Cycles sun of strength E gives E/pi * albedo
            ob.data.energy = float(L.intensity * np.pi)
            ob.data.angle = np.radians(self.opts.sun_angle_deg)

    def _camera(self, camera: CameraModel, T_wc: np.ndarray):
        sc, cd = self.scene, self.cam.data
        W, H = camera.width, camera.height
        r = sc.render
        r.resolution_x, r.resolution_y = W, H
        # Blender: fy = fx / ycor, ycor = pixel_aspect_y / pixel_aspect_x (both >= 1)
        ratio = camera.fx / camera.fy
        r.pixel_aspect_x, r.pixel_aspect_y = (1.0, ratio) if ratio >= 1 else (1.0 / ratio, 1.0)
        ycor = ratio
        cd.type = "PERSP"
        cd.sensor_fit = "HORIZONTAL"
        cd.sensor_width = SENSOR_WIDTH_MM
        cd.lens = camera.fx * SENSOR_WIDTH_MM / W
        # principal point: pixel (u, v) centre is window (u + 0.5, H - v - 0.5); the shift moves the
        # window centre relative to the optical axis, in units of the image width
        cd.shift_x = (W / 2 - camera.cx - 0.5) / W
        cd.shift_y = (camera.cy + 0.5 - H / 2) * ycor / W
        cd.clip_start, cd.clip_end = self.znear, self.zfar
        self.cam.matrix_world = _matrix(T_wc @ CV_TO_BLENDER)

    # --- rendering -----------------------------------------------------------------------------
    def _sync(self, scene: FrameScene, camera: CameraModel, T_wc: np.ndarray, ir_curve: IRCurve = DEFAULT_IR_CURVE):
        counts: dict[Path, int] = {}
        used = set()
        for o in scene.objects:
            k = counts.get(o.mesh_path, 0)
            counts[o.mesh_path] = k + 1
            ob = self._object(o.mesh_path, k)
            used.add(ob.name)
            ob.matrix_world = _matrix(_object_matrix(o))
            ob.pass_index = int(o.instance_id)
            self._set_material(ob.data.materials[0], o.material, ir_curve=ir_curve)
            ob["synth_id"] = int(o.instance_id)
        while len(self._meshes) > max(MAX_MESHES, len(used)):
            key, ob = next(iter(self._meshes.items()))
            if ob.name in used:
                self._meshes.move_to_end(key)
                continue
            del self._meshes[key]
            self._delete_object(ob)
        for ob in self._meshes.values():
            hide = ob.name not in used
            if ob.hide_render != hide:
                ob.hide_render = hide
            if ob.visible_camera is False:
                ob.visible_camera = True
        names = set()
        for s in scene.surfaces:
            ob = self._surface(s.name)
            names.add(s.name)
            mat = self._surface_texture_material(ob, s.texture)
            sx, sy = s.size[0] / s.tile_m, s.size[1] / s.tile_m
            self._set_material(mat, s.material, uv=(sx, sy), ir_curve=ir_curve)
            S = np.diag([s.size[0], s.size[1], 1.0, 1.0])
            ob.matrix_world = _matrix(np.asarray(s.T_world_surface, float) @ S)
            # walls and floor are backdrop: seen by the camera and in reflections, but they neither
            # shadow the lamps nor box the sky in (the raster backend has no shadows or occlusion)
            backdrop = s.name != "table"
            if ob.visible_shadow == backdrop:
                ob.visible_shadow = not backdrop
            if ob.visible_diffuse == backdrop:
                ob.visible_diffuse = not backdrop
        for name, ob in self._surfaces.items():
            hide = name not in names
            if ob.hide_render != hide:
                ob.hide_render = hide
        self._lights(scene.lights)
        self._environment(scene.environment, scene.exposure)
        self._camera(camera, T_wc)

    def _set_mode(self, mode: str, shaded: bool = False):
        """'beauty', or 'truth' (one centred sample; ``shaded`` keeps the real materials for the
        IR AOV, otherwise an emission override makes it nearly free)."""
        cy, o = self.scene.cycles, self.opts
        override = None if (mode == "beauty" or shaded) else self._truth_material
        if self._view_layer.material_override != override:
            self._view_layer.material_override = override
        unlit = mode != "beauty" and shaded
        for mat in self.bpy.data.materials:
            nodes = mat.node_tree.nodes if mat.node_tree else None
            if nodes is not None and "out_truth" in nodes and nodes["out_truth"].is_active_output != unlit:
                nodes["out_truth"].is_active_output = unlit
                nodes["out_beauty"].is_active_output = not unlit
        if mode == "beauty":
            cy.samples = o.samples
            cy.filter_width = o.filter_width
            cy.use_denoising = o.denoise
            cy.use_adaptive_sampling = o.adaptive_threshold > 0
            cy.max_bounces = o.max_bounces
            cy.use_light_tree = o.light_tree
            self._out_rgb.mute, self._out_gt.mute = False, True
        else:
            cy.samples = 1
            cy.filter_width = 0.01
            cy.use_denoising = False
            cy.use_adaptive_sampling = False
            cy.max_bounces = 0
            cy.use_light_tree = False
            self._out_rgb.mute, self._out_gt.mute = True, False


def _object_matrix(o) -> np.ndarray:
    s = float(getattr(o, "scale", 1.0))
    return np.asarray(o.T_world_obj, float) @ np.diag([s, s, s, 1.0])


def _matrix(T: np.ndarray):
    from mathutils import Matrix
    return Matrix(np.asarray(T, float).tolist())
