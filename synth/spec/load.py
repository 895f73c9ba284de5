"""Loading a YAML spec into a validated :class:`~synth.spec.schema.Spec`.

Every problem becomes one :class:`~synth.errors.SynthError` line that names the file and the
field path, e.g. ``demo.yaml: objects[2].count: must be >= 1``.
"""

from __future__ import annotations

import copy
import hashlib
import json
from pathlib import Path

import yaml
from pydantic import ValidationError

from synth.confinement import check_confined, read_text
from synth.errors import SynthError, describe_validation_error, field_path, model_fields_at
from synth.spec.schema import SENSOR_NAMES, Spec
from synth.spec.variants import combinations, get_path, is_number, set_path, slug


def format_validation_error(name: str, exc: ValidationError) -> str:
    path, msg = describe_validation_error(exc, skip=SENSOR_NAMES, fields_at=lambda loc: model_fields_at(Spec, loc))
    return f"{name}: {path}: {msg}"


def parse_spec(data, name: str) -> Spec:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SynthError(f"{name}: <root>: a spec must be a mapping of fields, not {type(data).__name__}")
    try:
        spec = Spec.model_validate(data)
    except ValidationError as exc:
        raise SynthError(format_validation_error(name, exc)) from None
    cross_check(spec, name)
    return spec


def cross_check(spec: Spec, name: str) -> None:
    """Checks between fields of different sections (each names the field that is out of place)."""
    cam, motion = spec.camera, spec.camera_motion
    lo, hi = motion.distance
    if spec.placement.mode == "tabletop" or motion.mode != "fixed":
        if hi >= cam.zfar:
            raise SynthError(f"{name}: camera_motion.distance: {hi} m is beyond the far plane "
                             f"(camera.zfar {cam.zfar} m): the objects would not be rendered")
        if lo <= cam.znear:
            raise SynthError(f"{name}: camera_motion.distance: {lo} m is inside the near plane "
                             f"(camera.znear {cam.znear} m)")
    if spec.placement.mode == "free":
        v = spec.placement.volume
        near, far = v.center[2] - v.extent[2], v.center[2] + v.extent[2]
        if near <= cam.znear or far >= cam.zfar:
            raise SynthError(f"{name}: placement.volume: its depth span [{near:g}, {far:g}] m must lie between "
                             f"camera.znear ({cam.znear} m) and camera.zfar ({cam.zfar} m)")


# A spec is a small document: bounds on its size and on what its aliases expand to.
MAX_SPEC_BYTES = 1 << 20
MAX_NODES = 100_000


def _children(node) -> list:
    if isinstance(node, yaml.MappingNode):
        return [x for kv in node.value for x in kv]
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    return []


UNORDERED_TAGS = ("tag:yaml.org,2002:set",)


def _check_nodes(root, name: str) -> None:
    """Refuse duplicate keys (at any depth, naming the line), aliases that refer to themselves,
    and documents whose aliases expand to more than MAX_NODES values (an alias bomb)."""
    sizes: dict[int, int] = {}
    active: set[int] = set()
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            active.discard(key)
            sizes[key] = 1 + sum(sizes[id(c)] for c in _children(node))
            if sizes[key] > MAX_NODES:
                raise SynthError(f"{name}: line {node.start_mark.line + 1}: the document expands to more than "
                                 f"{MAX_NODES} values (aliases repeated too often)")
            continue
        if key in sizes:
            continue
        if key in active:
            raise SynthError(f"{name}: line {node.start_mark.line + 1}: an alias refers to the node that holds it")
        active.add(key)
        if node.tag in UNORDERED_TAGS:
            raise SynthError(f"{name}: line {node.start_mark.line + 1}: a YAML {node.tag.rsplit(':', 1)[-1]} has no "
                             f"order (its iteration depends on PYTHONHASHSEED): write a list [a, b]")
        if isinstance(node, yaml.MappingNode):
            seen: dict = {}
            for k, _ in node.value:
                if isinstance(k, yaml.ScalarNode) and k.tag != "tag:yaml.org,2002:merge":
                    ident = (k.tag, k.value)
                    if ident in seen:
                        raise SynthError(f"{name}: line {k.start_mark.line + 1}: duplicate key {k.value!r} "
                                         f"(first on line {seen[ident] + 1})")
                    seen[ident] = k.start_mark.line
        stack.append((node, True))
        for c in _children(node):
            if id(c) in active:
                raise SynthError(f"{name}: line {c.start_mark.line + 1}: an alias refers to the node that holds it")
            if id(c) not in sizes:
                stack.append((c, False))


def _yaml_error(exc, name: str) -> SynthError:
    if isinstance(exc, yaml.reader.ReaderError):
        return SynthError(f"{name}: character {chr(exc.character) if isinstance(exc.character, int) else exc.character!r}"
                          f" at position {exc.position}: control characters are not allowed in YAML")
    mark = getattr(exc, "problem_mark", None)
    where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
    return SynthError(f"{name}: {where}{getattr(exc, 'problem', None) or 'invalid YAML'}")


def read_yaml(text: str, name: str):
    """YAML text -> Python data: safe types only, no duplicate keys, bounded alias expansion."""
    if len(text) > MAX_SPEC_BYTES:
        raise SynthError(f"{name}: {len(text)} bytes; a spec is at most {MAX_SPEC_BYTES} bytes")
    try:
        loader = yaml.SafeLoader(text)        # the reader refuses control characters here already
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, name) from None
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, name)
        return loader.construct_document(node)
    except yaml.YAMLError as exc:
        raise _yaml_error(exc, name) from None
    except RecursionError:
        raise SynthError(f"{name}: nested too deeply") from None
    finally:
        loader.dispose()


def load_spec(path: str | Path) -> Spec:
    path = Path(path)
    name = path.name
    if not path.is_file():
        raise SynthError(f"{path}: spec file not found")
    try:
        size = path.stat().st_size
        if size > MAX_SPEC_BYTES:
            raise SynthError(f"{name}: {size} bytes; a spec is at most {MAX_SPEC_BYTES} bytes")
        text = read_text(path, name, MAX_SPEC_BYTES, encoding="utf-8", confine=False)
    except OSError as exc:
        raise SynthError(f"{name}: cannot read ({exc.strerror or exc})") from None
    return parse_spec(inline_params_file(read_yaml(text, name), path), name)


def inline_params_file(data, spec_path: Path):
    """``sensor: {name, params_file: FILE}``: the parameters of FILE (``synth sensor-fit``'s params.yaml,
    ``{name, params}`` or a plain mapping; relative to the spec's folder), under the spec's own
    ``params``, are inlined so the spec (and its fingerprint) carries them."""
    sensor = data.get("sensor") if isinstance(data, dict) else None
    if not isinstance(sensor, dict) or "params_file" not in sensor:
        return data
    name = spec_path.name
    ref = sensor["params_file"]
    if not isinstance(ref, str) or not ref:
        raise SynthError(f"{name}: sensor.params_file: expected a file path, got {ref!r}")
    f = Path(ref) if Path(ref).is_absolute() else spec_path.parent / ref
    if "\x00" in ref:
        raise SynthError(f"{name}: sensor.params_file: the path holds a NUL byte")
    check_confined(f, f"{name}: sensor.params_file")
    if not f.exists():
        raise SynthError(f"{name}: sensor.params_file: {f} not found")
    loaded = read_yaml(read_text(f, f"{name}: sensor.params_file", MAX_SPEC_BYTES),
                       f"{name}: sensor.params_file {f.name}")
    if isinstance(loaded, dict) and "params" in loaded:
        if loaded.get("name") not in (None, sensor.get("name")):
            raise SynthError(f"{name}: sensor.params_file: {f.name} holds parameters of {loaded.get('name')!r}, "
                             f"the spec's sensor is {sensor.get('name')!r}")
        loaded = loaded["params"]
    if not isinstance(loaded, dict):
        raise SynthError(f"{name}: sensor.params_file: {f.name} must hold a mapping of parameters")
    own = sensor.get("params") or {}
    if not isinstance(own, dict):
        return data                 # the schema reports the bad params
    unchecked = sensor.get("params_file_unchecked", False)
    if not isinstance(unchecked, bool):
        raise SynthError(f"{name}: sensor.params_file_unchecked: expected true or false, got {unchecked!r}")
    merged = {k: v for k, v in sensor.items() if k not in ("params_file", "params_file_unchecked")} | \
        {"params": loaded | own}
    if not unchecked:
        _check_envelope(merged, f"{name}: sensor.params_file {f.name}")
    return data | {"sensor": merged}


def _check_envelope(sensor: dict, where: str) -> None:
    """A params file under which the sensor's own calibration targets lose the published envelope
    (synth.sensors.tof.envelope_problems) is refused, naming the field, unless the spec says
    ``params_file_unchecked: true``. Parameters the schema rejects are left to the schema's error."""
    from synth.sensors import SENSORS
    from synth.sensors.tof import ToFParams, envelope_problems
    cls = SENSORS.get(sensor.get("name"))
    model = getattr(cls, "Params", None)
    if model is None or not issubclass(model, ToFParams):
        return
    try:
        p = model.model_validate(sensor.get("params") or {})
    except ValidationError:
        return
    bad = envelope_problems(p)
    if bad:
        field, why = bad[0]
        raise SynthError(f"{where}: params.{field}: outside the published envelope: {why} "
                         f"(set sensor.params_file_unchecked: true to use it anyway)")


def with_overrides(spec: Spec, name: str, **fields) -> Spec:
    """Apply command-line overrides (``scenes``, ``seed``, ``backend``, ``sensor``), re-validated."""
    data = spec.model_dump(mode="json")
    if fields.get("scenes") is not None:
        data["dataset"]["scenes"] = fields["scenes"]
    if fields.get("seed") is not None:
        data["dataset"]["seed"] = fields["seed"]
    if fields.get("backend") is not None:
        data["backend"] = fields["backend"]
    if fields.get("sensor") is not None and fields["sensor"] != data["sensor"]["name"]:
        data["sensor"] = {"name": fields["sensor"]}
    return parse_spec(data, name)


def content_fingerprint(spec: Spec) -> str:
    """Hash of everything that decides frame content (the scene count only extends a dataset)."""
    data = spec.model_dump(mode="json")
    data["dataset"].pop("scenes")
    blob = json.dumps(data, sort_keys=True, separators=(",", ":")).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


def expand(spec, name: str) -> list[tuple[str, dict, object]]:
    """(variant name, swept values, spec) for every variant; [] without a sweep. Every variant is
    parsed and cross-checked here; a bad one raises naming the axis (or axes) and the variant."""
    if not spec.sweep:
        return []
    base = spec.model_dump(mode="json")
    base["sweep"] = None
    out = []
    for k, values in enumerate(combinations(spec.sweep)):
        data = copy.deepcopy(base)
        for p, v in values.items():
            set_path(data, p, v, name)
            old = get_path(base, p)
            if isinstance(old, int) and not isinstance(old, bool) and is_number(v) and not isinstance(v, bool):
                set_path(data, p, int(round(v)), name)
                values[p] = int(round(v))
        try:
            variant = parse_spec(data, name)
        except SynthError as exc:
            msg = str(exc)
            named = [p for p in values if p in msg] or list(values)
            where = ", ".join(f"{p}={values[p]!r}" for p in named)
            raise SynthError(f"{msg} (in sweep variant {k}: {where})") from None
        label = f"{k:03d}_" + ",".join(f"{p.split('.')[-1]}={slug(v)}" for p, v in values.items())
        out.append((label[:120], values, variant))
    return out
