"""The scene-spec schema: every field a YAML spec may hold, with its default and bounds.

Unknown keys are errors. Ranges are written either as one number or as ``[low, high]``;
a draw from a range is uniform. ``synth schema`` exports this as JSON Schema.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Optional, Union

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_serializer, model_validator

from synth.confinement import SpecPath
from synth.library_format import JPEG_QUALITY

PathStr = Annotated[str, SpecPath()]            # a file or folder the spec names (confined by the service)


def _accepts_bool(tp) -> bool:
    import typing
    if tp is bool or tp is Any:
        return True
    if typing.get_origin(tp) is Literal:
        return any(isinstance(a, bool) for a in typing.get_args(tp))
    return any(_accepts_bool(a) for a in typing.get_args(tp))


class Strict(BaseModel):
    # Every number is finite (NaN / inf are refused where they are read, naming the field).
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _no_yaml_booleans_as_numbers(cls, data):
        """``scenes: yes`` is YAML's True: refused where a number is meant, not counted as 1."""
        if not isinstance(data, dict):
            return data
        out = dict(data)
        for k, v in data.items():
            f = cls.model_fields.get(k) if isinstance(k, str) else None
            if f is None or _accepts_bool(f.annotation):
                continue
            # the boolean becomes text the number parser refuses, so the error names the field itself
            shown = lambda x: f"YAML boolean {x}" if isinstance(x, bool) else x  # noqa: E731
            if isinstance(v, bool):
                out[k] = shown(v)
            elif isinstance(v, (list, tuple)) and any(isinstance(x, bool) for x in v):
                out[k] = [shown(x) for x in v]
        return out


def _as_range(v):
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return (v, v)
    return v


def _check_range(v):
    if v is not None and v[0] > v[1]:
        raise ValueError(f"low must be <= high, got [{v[0]}, {v[1]}]")
    return v


FloatRange = Annotated[tuple[float, float], Field(description="a number or [low, high]")]
IntRange = Annotated[tuple[int, int], Field(description="an integer or [low, high]")]


def ranges(*names):
    """Validators that accept a scalar or a pair for the named fields, and check low <= high."""
    return {
        "_pre": field_validator(*names, mode="before")(lambda cls, v: _as_range(v)),
        "_post": field_validator(*names)(lambda cls, v: _check_range(v)),
    }


RANGE_BOUNDS: dict[str, str] = {}    # "Class.field" -> the span within() enforces (for the reference)


def _interval(gt=None, ge=None, lt=None, le=None) -> str:
    lo = f"({gt:g}" if gt is not None else (f"[{ge:g}" if ge is not None else "(-inf")
    hi = f"{lt:g})" if lt is not None else (f"{le:g}]" if le is not None else "inf)")
    return f"{lo}, {hi}"


def within(*names, gt=None, ge=None, lt=None, le=None):
    """Validators bounding every value of the named ranges (or numbers): physically meaningful spans."""
    import sys
    span = _interval(gt, ge, lt, le)
    owner = sys._getframe(1).f_locals.get("__qualname__", "")      # the class body calling us
    for n in names:
        RANGE_BOUNDS[f"{owner}.{n}"] = span

    def check(cls, v):
        if v is None:
            return v
        for x in (v if isinstance(v, tuple) else (v,)):
            if (gt is not None and not x > gt) or (ge is not None and not x >= ge) or \
                    (lt is not None and not x < lt) or (le is not None and not x <= le):
                shown = list(v) if isinstance(v, tuple) else v
                raise ValueError(f"must lie in {span}, got {shown}")
        return v
    return {f"_within_{'_'.join(names)}": field_validator(*names)(check)}


MAX_FRAMES = 1_000_000       # frames in one dataset (the plan is arithmetic; this bounds lists and ledger)


class Dataset(Strict):
    name: str = Field("synth", pattern=r"^[A-Za-z0-9_.-]+$", description="dataset and scene-name prefix")
    scenes: int = Field(1, ge=1, le=MAX_FRAMES, description="number of scenes")
    frames_per_scene: int = Field(1, ge=1, le=99999)
    seed: int = Field(0, ge=0, lt=2**63)
    test_fraction: float = Field(0.1, ge=0.0, le=1.0, description="share of scenes in the test list")

    @model_validator(mode="after")
    def _total(self):
        if self.scenes * self.frames_per_scene > MAX_FRAMES:
            raise ValueError(f"scenes x frames_per_scene = {self.scenes * self.frames_per_scene} frames; at most "
                             f"{MAX_FRAMES} in one dataset (split a larger set into several)")
        return self


class Camera(Strict):
    preset: Literal["azure_kinect_720p", "custom"] = "azure_kinect_720p"
    resolution: tuple[int, int] | None = Field(None, description="[width, height]; scales the preset")
    fx: float | None = Field(None, gt=0, le=1e6)
    fy: float | None = Field(None, gt=0, le=1e6)
    cx: float | None = Field(None, ge=-1e5, le=1e5)
    cy: float | None = Field(None, ge=-1e5, le=1e5)
    distortion: list[Annotated[float, Field(ge=-1e4, le=1e4)]] | None = Field(
        None, description="[] (pinhole), 5 or 8 OpenCV coefficients")
    znear: float = Field(0.05, gt=0, le=100)
    zfar: float = Field(20.0, gt=0, le=10000)

    @field_validator("resolution")
    @classmethod
    def _res(cls, v):
        if v is not None and (v[0] < 16 or v[1] < 16 or v[0] > 8192 or v[1] > 8192):
            raise ValueError("width and height must lie in 16..8192")
        return v

    @field_validator("distortion")
    @classmethod
    def _dist(cls, v):
        if v is not None and len(v) not in (0, 4, 5, 8):
            raise ValueError("needs 0, 4, 5 or 8 coefficients (OpenCV order)")
        return v

    @model_validator(mode="after")
    def _custom(self):
        if self.znear >= self.zfar:
            raise ValueError(f"znear ({self.znear}) must be < zfar ({self.zfar})")
        if self.preset == "custom":
            missing = [k for k in ("resolution", "fx", "fy", "cx", "cy") if getattr(self, k) is None]
            if missing:
                raise ValueError(f"preset 'custom' needs {', '.join(missing)}")
        return self


class ObjectGroup(Strict):
    """Draw ``count`` distinct assets from ``assets`` per scene."""

    assets: Union[Literal["all"], list[Union[str, int]]] = Field("all", description="'all' or names/ids")
    count: IntRange = (1, 1)
    scale: float = Field(1.0, gt=0, le=1000, description="model scale applied at load (e.g. 0.001 for mm models)")
    reflectivity_ir: Optional[FloatRange] = Field(
        None, description="850 nm reflectivity of these objects for the depth sensor (a number or [low, high] "
                          "drawn per scene); unset: the texture's mean linear albedo")
    locals().update(ranges("count", "reflectivity_ir"))

    @field_validator("reflectivity_ir")
    @classmethod
    def _refl(cls, v):
        if v is not None and not (0.0 <= v[0] and v[1] <= 1.0):
            raise ValueError("must lie in [0, 1]")
        return v

    @field_validator("count")
    @classmethod
    def _count(cls, v):
        if v[0] < 1:
            raise ValueError("must be >= 1")
        if v[1] > 1000:
            raise ValueError(f"at most 1000 objects per group, got {v[1]}")
        return v


class FreeVolume(Strict):
    center: tuple[float, float, float] = (0.0, 0.0, 0.9)
    extent: tuple[float, float, float] = Field((0.3, 0.2, 0.3), description="half sizes, camera frame")
    locals().update(within("center", ge=-100, le=100))
    locals().update(within("extent", ge=0, le=100))


class Mix(Strict):
    single: float = Field(0.2, ge=0, le=1e6)
    apart: float = Field(0.5, ge=0, le=1e6)
    cluttered: float = Field(0.3, ge=0, le=1e6)

    @model_validator(mode="after")
    def _sum(self):
        if self.single + self.apart + self.cluttered <= 0:
            raise ValueError("at least one of single, apart, cluttered must be > 0")
        return self


class AxesRotation(Strict):
    axes: list[Literal["x", "y", "z"]] = Field(min_length=1)


class Container(Strict):
    """An open box standing on the table (or the floor without one), centred under the camera target."""

    size: tuple[float, float, float] = Field((0.5, 0.4, 0.2), description="outer [x, y, z] size (m)")
    wall_thickness: float = Field(0.01, gt=0, le=1, description="walls and bottom (m)")
    texture: PathStr | None = Field(None, description="image for its faces (default: plain grey)")
    locals().update(within("size", gt=0, le=100))

    @model_validator(mode="after")
    def _walls(self):
        if 2 * self.wall_thickness >= min(self.size[:2]) or self.wall_thickness >= self.size[2]:
            raise ValueError(f"wall_thickness {self.wall_thickness:g} leaves no room inside a box of size "
                             f"{list(self.size)}")
        return self


class Physics(Strict):
    """Engine settings of ``mode: physics`` (PyBullet, fixed step and solver iterations)."""

    time_step: float = Field(1 / 240, gt=0, le=0.05, description="fixed simulation step (s)")
    solver_iterations: int = Field(50, ge=1, le=1000, description="constraint solver iterations per step (fixed)")
    max_time: float = Field(6.0, gt=0, le=120, description="simulated seconds per drop before giving up")
    rest_speed: float = Field(0.01, gt=0, le=10, description="every point slower than this (m/s): at rest")
    redrops: int = Field(2, ge=0, le=20, description="drops again of an object that fell off or kept moving, "
                                                     "before it is removed")
    friction: float = Field(0.6, ge=0, le=10, description="default; model_info.json 'friction' overrides")
    restitution: float = Field(0.1, ge=0, le=1, description="default; model_info.json 'restitution' overrides")


class Placement(Strict):
    mode: Literal["free", "tabletop", "physics"] = "tabletop"
    # free: DTTD's synthesizer behaviour, collision-free
    volume: FreeVolume = FreeVolume()
    rotation: Union[Literal["uniform"], AxesRotation] = "uniform"
    mix: Mix = Mix()
    apart_gap: float = Field(0.05, ge=0, le=10, description="min gap between objects in 'apart' frames (m)")
    # tabletop: stable resting poses on the support surface
    spread: float = Field(0.3, gt=0, le=100, description="radius of the assortment on the table (m)")
    min_gap: float = Field(0.005, ge=0, le=10, description="min gap between objects (m)")
    max_tries: int = Field(200, ge=1, le=100000)
    # physics: dropped under gravity onto a support and simulated until at rest (spread: drop radius)
    support: Literal["table", "floor", "container"] = Field("table", description="what the objects fall onto")
    container: Container = Container()
    pile: bool = Field(False, description="drop every object onto one spot, so that they stack")
    drop_height: FloatRange = Field((0.02, 0.15), description="gap between consecutive spawned objects (m)")
    physics: Physics = Physics()
    locals().update(ranges("drop_height"))
    locals().update(within("drop_height", ge=0, le=100))

    @model_serializer(mode="wrap")
    def _dump(self, handler):
        """The physics fields only in physics specs: a free or tabletop spec dumps (and so
        fingerprints its run folder) exactly as before they existed."""
        d = handler(self)
        if self.mode != "physics" and isinstance(d, dict):
            for k in PHYSICS_ONLY:
                d.pop(k, None)
        return d


PHYSICS_ONLY = ("support", "container", "pile", "drop_height", "physics")


class CameraMotion(Strict):
    mode: Literal["fixed", "random_views", "orbit"] = "random_views"
    distance: FloatRange = (0.7, 1.5)
    elevation_deg: FloatRange = (15.0, 60.0)
    roll_deg: FloatRange = (-10.0, 10.0)
    look_jitter: float = Field(0.03, ge=0, le=10, description="look-at point jitter (m)")
    # orbit: a half circle around the assortment per scene, like DTTD's cart captures
    sweep_deg: float = Field(180.0, gt=0, le=360)
    height: FloatRange = (0.3, 0.6)
    locals().update(ranges("distance", "elevation_deg", "roll_deg", "height"))
    locals().update(within("distance", gt=0, le=1000))
    locals().update(within("elevation_deg", ge=-90, le=90))
    locals().update(within("roll_deg", ge=-180, le=180))
    locals().update(within("height", ge=0, le=1000))


class Room(Strict):
    half_size: FloatRange = (1.8, 3.0)
    height: float = Field(2.6, gt=0, le=100)
    locals().update(ranges("half_size"))
    locals().update(within("half_size", gt=0, le=100))


class Table(Strict):
    size_x: FloatRange = (0.9, 1.4)
    size_y: FloatRange = (0.6, 1.0)
    height: float = Field(0.75, gt=0, le=10)
    locals().update(ranges("size_x", "size_y"))
    locals().update(within("size_x", "size_y", gt=0, le=100))


def _unit_range(v):
    if v is not None and not (0.0 <= v[0] and v[1] <= 1.0):
        raise ValueError("must lie in [0, 1]")
    return v


class BackgroundReflectivity(Strict):
    """850 nm reflectivity of the background surfaces for the depth sensor (a number or [low, high]
    drawn per scene); unset: the compressed curve of the texture's visible albedo."""

    table: Optional[FloatRange] = Field(None, description="table top, 0..1")
    floor: Optional[FloatRange] = Field(None, description="floor, 0..1")
    walls: Optional[FloatRange] = Field(None, description="walls, 0..1")
    locals().update(ranges("table", "floor", "walls"))
    _unit = field_validator("table", "floor", "walls")(lambda cls, v: _unit_range(v))


class Background(Strict):
    reflectivity_ir: BackgroundReflectivity = Field(
        BackgroundReflectivity(), description="850 nm reflectivity of table, floor and walls (depth sensor)")
    table: Table | None = Table()
    walls_probability: float = Field(0.85, ge=0, le=1)
    room: Room = Room()
    floor: bool = True
    textures: list[PathStr] = Field(default_factory=list,
                                description="user image folders for table/wall/floor textures")
    environment: Union[Literal["all", "none"], list[Annotated[str, SpecPath(names=True)]]] = Field(
        "all", description="CC0 environment maps by name (city, courtyard, forest, interior, night, studio, "
                           "sunrise, sunset), or paths to equirect EXR/PNG/JPEG files or folders")


class Lighting(Strict):
    preset: Union[Literal["normal", "dim", "dark"], list[Literal["normal", "dim", "dark"]]] = "normal"
    count: IntRange | None = None
    intensity: FloatRange | None = None
    ambient: FloatRange | None = None
    kelvin: FloatRange = (3000.0, 6500.0)
    elevation_deg: FloatRange = (25.0, 85.0)
    azimuth_deg: FloatRange = (0.0, 360.0)
    locals().update(ranges("count", "intensity", "ambient", "kelvin", "elevation_deg", "azimuth_deg"))
    locals().update(within("count", ge=1, le=64))
    locals().update(within("intensity", ge=0, le=1000))
    locals().update(within("ambient", ge=0, le=100))
    locals().update(within("kelvin", ge=1000, le=40000))
    locals().update(within("elevation_deg", ge=-90, le=90))
    locals().update(within("azimuth_deg", ge=-360, le=720))


class Materials(Strict):
    roughness: FloatRange = (0.5, 0.8)
    specular: FloatRange = (0.2, 0.4)
    hue_jitter: float = Field(0.0, ge=0, le=0.5, description="max hue shift (turns)")
    value: FloatRange = (1.0, 1.0)
    locals().update(ranges("roughness", "specular", "value"))
    locals().update(within("roughness", "specular", ge=0, le=1))
    locals().update(within("value", gt=0, le=100))


class Outputs(Strict):
    jpeg_quality: int = Field(JPEG_QUALITY, ge=1, le=100)
    visibility: bool = Field(True, description="per-object visible fraction (needs amodal passes)")
    amodal_masks: bool = Field(False, description="write NNNNN_amodal_<id>.png per object")
    extra_meta: bool = Field(True, description="camera pose, boxes, seed and lights in meta.json")


class BlenderOptions(Strict):
    """Cycles quality preset (the Blender backend)."""

    samples: int = Field(3, ge=1, le=4096, description="paths per pixel of the beauty render")
    denoise: bool = True
    denoiser_quality: Literal["fast", "balanced", "high"] = "fast"
    denoiser_prefilter: Literal["none", "fast", "accurate"] = Field(
        "fast", description="OIDN guide-pass prefilter; 'none' denoises from colour + albedo only")
    adaptive_threshold: float = Field(0.0, ge=0, le=1, description="noise threshold; 0 disables adaptive "
                                      "sampling (it only pays off from ~16 samples)")
    adaptive_min_samples: int = Field(0, ge=0, le=4096, description="0: Cycles' automatic minimum")
    max_bounces: int = Field(2, ge=0, le=64)
    diffuse_bounces: int = Field(1, ge=0, le=64, description="capped by max_bounces")
    glossy_bounces: int = Field(1, ge=0, le=64, description="capped by max_bounces")
    clamp_indirect: float = Field(10.0, ge=0, le=1e6, description="indirect sample clamp against fireflies (0 = off)")
    light_tree: bool = Field(False, description="Cycles light tree (pays off with many lamps)")
    filter_width: float = Field(1.5, ge=0.01, le=10, description="beauty pixel filter width (px)")
    texture_limit: Literal["OFF", "128", "256", "512", "1024", "2048", "4096", "8192"] = Field(
        "OFF", description="downscale textures above this size (simplify)")
    sun_angle_deg: float = Field(1.0, ge=0, le=90, description="angular diameter of the sun lamps")


class RenderSettings(Strict):
    device: Literal["auto", "cpu", "gpu"] = Field("auto", description="auto: a GPU when one is present")
    shadows: bool = Field(False, description="raster: shadow maps of the lights (PCF, penumbra from "
                          "render.blender.sun_angle_deg; about 2.8x the render stage on llvmpipe, "
                          "BENCHMARKS.md); Cycles always traces them")
    ambient_occlusion: bool = Field(True, description="raster: screen-space ambient occlusion of the "
                                    "ambient light (contact darkening); Cycles always traces it")
    ibl: bool = Field(False, description="raster: diffuse ambient light from the environment map's "
                      "irradiance (9 spherical-harmonic terms) instead of its mean colour (+1/3 "
                      "of the render stage on llvmpipe)")
    blender: BlenderOptions = BlenderOptions()


def _sensor_specs():
    """``sensor``: a tagged union by ``sensor.name``, one branch per registered sensor model with its
    own parameter model (``synth.sensors``: ``Sensor.Params``)."""
    from pydantic import create_model, field_serializer

    from synth.sensors import SENSORS

    def dump_set(self, v):          # only the parameters the spec sets (stable run fingerprints)
        return v.model_dump(mode="json", exclude_unset=True)

    branches = []
    for name, cls in SENSORS.items():
        branches.append(create_model(
            cls.Params.__name__.removesuffix("Params") + "Sensor", __base__=Strict, __module__=__name__,
            __doc__=cls.__doc__,
            __validators__={"_dump": field_serializer("params")(dump_set)},
            name=(Literal[name], Field(description="sensor model")),
            params=(cls.Params, Field(default_factory=cls.Params,
                                      description="the model's parameters (see the sensor tables)"))))
    return tuple(branches)


SENSOR_SPECS = _sensor_specs()
SENSOR_NAMES = frozenset(b.model_fields["name"].annotation.__args__[0] for b in SENSOR_SPECS)
SensorSpec = Annotated[Union[SENSOR_SPECS], Field(discriminator="name")]


class Spec(Strict):
    """A synth scene spec."""

    version: Literal[1] = 1
    dataset: Dataset = Dataset()
    camera: Camera = Camera()
    sensor: SensorSpec = Field(default_factory=lambda: SENSOR_SPECS[0](name="ideal"),
                               description="sensor model: a name, or {name, params}")
    backend: str = "raster"
    render: RenderSettings = RenderSettings()
    asset_library: PathStr | None = Field(None, description="folder with classes.txt + objects/ (default: bundled)")
    asset_folders: list[PathStr] = Field(default_factory=list, description="extra folders of OBJ/GLB/PLY models")
    objects: list[ObjectGroup] = Field(default_factory=lambda: [ObjectGroup(assets="all", count=(3, 5))],
                                       min_length=1)
    placement: Placement = Placement()
    camera_motion: CameraMotion = CameraMotion()
    background: Background = Background()
    lighting: Lighting = Lighting()
    materials: Materials = Materials()
    outputs: Outputs = Outputs()
    sweep: dict[str, Any] | None = Field(
        None, description="domain-randomisation sweep: dotted field path -> values (Cartesian product), or "
                          "{mode: grid|random, variants, seed, axes, zip} (see synth/spec/variants.py)")

    @field_validator("sweep")
    @classmethod
    def _sweep(cls, v):
        if v is not None:
            from synth.spec.variants import check_form
            check_form(v)
        return v

    @field_validator("sensor", mode="before")
    @classmethod
    def _sensor_name(cls, v):
        if isinstance(v, str):
            return {"name": v}
        if isinstance(v, dict) and "name" not in v:
            return {"name": "ideal", **v}
        return v
