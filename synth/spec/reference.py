"""The spec reference (every field, its type, default and meaning), generated from the schema.

``synth schema --markdown`` prints it; ``synth/spec/README.md`` is this output, and a test keeps
the two equal.
"""

from __future__ import annotations

import json

from pydantic import BaseModel

from synth.sensors import SENSORS
from synth.spec.schema import Spec

HEADER = """# Scene specs

A spec is a YAML file validated against `synth/spec/schema.py` (unknown keys are errors; every
error is one line naming the file and the field). Ranges are a number or `[low, high]`, drawn
uniformly. `synth validate SPEC` checks a spec, `synth schema` prints the JSON Schema. The
bundled specs: `scene_specs/demo.yaml` (every feature, quick) and
`scene_specs/dttd_synthetic.yaml` (DTTD-style 20k set).

Every number is finite and bounded (the table gives each field's bounds where the schema sets
them); duplicate keys are errors (naming the line), as are aliases that expand to more than
100,000 values and specs over 1 MB. Checks across sections: `camera_motion.distance` lies between
`camera.znear` and `camera.zfar`; `placement.volume` (free) lies in front of the near plane; a
dataset holds at most 1,000,000 frames; an object appears at most once per group, and groups
that share objects must leave each group its count.

Sweeps: `sweep: {dotted.field: [values, ...], ...}` renders the Cartesian product of the values,
each variant a dataset in its own sub-folder of `--out`, indexed in `sweep.json`
(`synth/spec/variants.py`). `sweep: {mode: random, variants: N, seed: S, axes: {field: [lo, hi] |
{log_uniform: [lo, hi]} | {choices: [...]}}, zip: [[field, field]]}` draws N variants instead
(zipped axes share one draw); `mode: grid` with `axes` and `zip` walks zipped lists in step.
Every variant is validated before anything renders; a bad one is refused naming the axis and the
variant.

This table is generated from the schema (`synth schema --markdown`).

| field | type | default | meaning |
|---|---|---|---|
"""


# What the schema's fields do where their Field() carries no description.
NOTES = {
    "dataset.frames_per_scene": "frames per scene (views of one assortment, or one orbit)",
    "dataset.seed": "root of every random draw: (seed, scene, frame, stage) -> generator",
    "camera.preset": "azure_kinect_720p: DTTD's colour camera (intrinsics + 8 rational coefficients); custom: give all",
    "camera.fx": "focal length x (px); overrides the preset", "camera.fy": "focal length y (px)",
    "camera.cx": "principal point x (px, pixel centres at integers)", "camera.cy": "principal point y (px)",
    "camera.znear": "near clip (m)", "camera.zfar": "far clip (m); depth beyond is 0",
    "sensor.name": "ideal, azure_kinect_nfov_unbinned / _nfov_binned / _wfov_binned / _wfov_unbinned, iphone_lidar",
    "backend": "raster (fast, default), pyrender, blender (Cycles)",
    "render.blender.denoise": "OpenImageDenoise on the beauty render",
    "render.blender.denoiser_quality": "OIDN quality", "render.blender.max_bounces": "total light bounces",
    "objects": "object groups; each frame holds count distinct assets drawn from each group",
    "placement.mode": "free: DTTD's synthesizer (random movement and rotation); tabletop: stable resting poses; "
                      "physics: dropped with PyBullet onto the support and simulated until at rest (piles, leaning, "
                      "stacked; see synth/sampling/README.md)",
    "placement.spread": "tabletop: radius of the assortment on the table; physics: radius of the drop area on a "
                        "table or floor (m)",
    "placement.support": "physics: what the objects fall onto: the table (background.table), the floor, or the "
                         "container (an open box on the table, or on the floor without one)",
    "placement.container.size": "physics, support container: outer [x, y, z] size (m)",
    "placement.physics.redrops": "physics: drops again of an object that fell off the support or kept moving, "
                                 "before it is removed (the frames' `placement` meta lists both)",
    "placement.volume.center": "free: centre of the volume, camera frame (m)",
    "placement.rotation": "free: 'uniform' on SO(3), or {axes: [x, y, z]} uniform angles about those axes",
    "placement.mix.single": "free: weight of single-object frames",
    "placement.mix.apart": "free: weight of frames with objects kept apart",
    "placement.mix.cluttered": "free: weight of cluttered frames (pushed apart until collision-free)",
    "placement.max_tries": "draws per object before it is left out",
    "camera_motion.mode": "fixed, random_views (look-at views on a shell), orbit (smooth revolution per scene)",
    "camera_motion.sweep_deg": "orbit: angle swept over a scene's frames",
    "background.table": "the support surface (null: none)",
    "background.walls_probability": "share of scenes with room walls (otherwise the environment shows)",
    "background.room.height": "wall height (m)", "background.floor": "a textured floor under the table",
    "lighting.preset": "normal, dim, dark (DTTD's conditions), or a list to draw from per scene",
    "lighting.count": "number of lights (default from the preset)",
    "lighting.intensity": "per-light intensity, 1 = a bright room (default from the preset)",
    "lighting.ambient": "ambient level from the environment (default from the preset)",
    "outputs.jpeg_quality": "quality of NNNNN_color.jpg",
    "lighting.kelvin": "colour temperature of each light (K)",
    "lighting.elevation_deg": "light elevation above the horizon (degrees)",
    "lighting.azimuth_deg": "light azimuth (degrees)",
    "camera_motion.distance": "camera distance to the objects (m)",
    "camera_motion.elevation_deg": "random_views: camera elevation above the table plane (degrees)",
    "camera_motion.roll_deg": "random_views: in-plane roll (degrees)",
    "camera_motion.height": "orbit: camera height above the objects' centre (m)",
    "materials.roughness": "surface roughness per object and scene",
    "materials.specular": "specular level (Blender's convention: 0.5 = F0 0.04)",
    "materials.value": "texture brightness multiplier",
    "objects[].count": "distinct assets per frame from this group",
    "objects[].assets": "'all', or asset names / ids (classes.txt order)",
}


def _type(ann) -> str:
    import types
    from typing import Annotated, get_args, get_origin
    origin = get_origin(ann)
    if origin is None:
        return ann.__name__ if isinstance(ann, type) else str(ann).replace("typing.", "")
    args = get_args(ann)
    if origin in (types.UnionType,) or str(origin) == "typing.Union":
        return " or ".join(_type(a) for a in args).replace("NoneType", "null")
    if str(origin) == "typing.Literal":
        return " / ".join(repr(a) for a in args)
    if origin is Annotated:
        return _type(args[0])
    return f"{getattr(origin, '__name__', str(origin))}[{', '.join(_type(a) for a in args)}]"


def _rows(model: type[BaseModel], prefix: str = ""):
    for name, f in model.model_fields.items():
        path = f"{prefix}{name}"
        if path == "sensor":
            names = " / ".join(repr(n) for n in SENSORS)
            yield f"| `sensor.name` | {names} | `ideal` | {NOTES['sensor.name']} (a bare name is short for {{name: ...}}) |"
            yield "| `sensor.params` | mapping | `{}` | the sensor's parameters: see [Sensor parameters](#sensor-parameters) |"
            continue
        ann = f.annotation
        sub = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
        if sub is not None:
            yield from _rows(sub, path + ".")
            continue
        from pydantic import TypeAdapter
        default = TypeAdapter(ann).dump_python(f.get_default(call_default_factory=True), mode="json")
        text = json.dumps(default) if not isinstance(default, str) else default
        from synth.spec.schema import RANGE_BOUNDS
        bounds = _bounds(f) or (f"in {RANGE_BOUNDS[model.__name__ + '.' + name]}"
                                if model.__name__ + "." + name in RANGE_BOUNDS else "")
        desc = ((NOTES.get(path) or f.description or "") + (f" [{bounds}]" if bounds else "")).replace("|", "/")
        yield f"| `{path}` | {_type(ann)} | `{text}` | {desc} |"
        from typing import get_args, get_origin
        item = get_args(ann)[0] if get_origin(ann) is list and get_args(ann) else None
        if isinstance(item, type) and issubclass(item, BaseModel):
            yield from _rows(item, path + "[].")


SENSOR_HEADER = """
## Sensor parameters

`sensor: {name: NAME, params: {...}}`: each sensor model's parameters (`synth/sensors`: the
model's `Params`), validated like every other field (unknown or out-of-range parameters are one
line naming `sensor.params.<field>`). Sensors with the same parameters share one table; where
their defaults differ, the default column lists each. Physics and sources:
`synth/sensors/README.md`.
"""


def _default_text(field) -> str:
    from pydantic import TypeAdapter
    value = TypeAdapter(field.annotation).dump_python(field.get_default(call_default_factory=True), mode="json")
    return json.dumps(value) if not isinstance(value, str) else value


def sensor_tables() -> str:
    groups: dict[tuple, list[str]] = {}
    for name, cls in SENSORS.items():
        groups.setdefault(tuple(cls.Params.model_fields), []).append(name)
    out = [SENSOR_HEADER]
    for fields, names in groups.items():
        models = [SENSORS[n].Params for n in names]
        out.append(f"### {', '.join(f'`{n}`' for n in names)}\n")
        common = next(c for c in models[0].__mro__ if all(issubclass(m, c) for m in models))
        out.append((common.__doc__ or "").strip().splitlines()[0] + "\n")
        if not fields:
            out.append("No parameters.\n")
            continue
        out.append("| parameter | type | default | meaning |\n|---|---|---|---|")
        for key, f, defaults in _param_rows(models):
            if len(set(defaults)) == 1:
                dtext = f"`{defaults[0]}`"
            else:
                dtext = "; ".join(f"`{d}` ({n})" for n, d in zip(names, defaults))
            bounds = _bounds(f)
            desc = ((f.description or "") + (f" [{bounds}]" if bounds else "")).replace("|", "/")
            out.append(f"| `{key}` | {_type(f.annotation)} | {dtext} | {desc} |")
        out.append("")
    return "\n".join(out)


def _param_rows(models, prefix=""):
    """(dotted name, field, per-model default texts) of the models' fields, nested models expanded."""
    from typing import get_args
    for key, f in models[0].model_fields.items():
        yield prefix + key, f, [_default_text(m.model_fields[key]) for m in models]
        sub = [a for a in get_args(f.annotation) if isinstance(a, type) and issubclass(a, BaseModel)]
        if sub:
            yield from _param_rows(sub, prefix + key + ".")


def _bounds(f) -> str:
    parts = []
    for m in f.metadata:
        for attr, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            v = getattr(m, attr, None)
            if v is not None:
                parts.append(f"{sym} {v:g}" if isinstance(v, (int, float)) else f"{sym} {v}")
    return ", ".join(parts)


def markdown() -> str:
    return HEADER + "\n".join(_rows(Spec)) + "\n" + sensor_tables()
