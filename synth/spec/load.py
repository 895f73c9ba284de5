"""Loading a YAML spec into a validated :class:`~synth.spec.schema.Spec`.

Every problem becomes one :class:`~synth.errors.SynthError` line that names the file and the
field path, e.g. ``demo.yaml: objects[2].count: must be >= 1``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import yaml
from pydantic import ValidationError

from synth.errors import SynthError, describe_validation_error, field_path, model_fields_at
from synth.spec.schema import SENSOR_NAMES, Spec

def format_validation_error(name: str, exc: ValidationError) -> str:
    path, msg = describe_validation_error(exc, skip=SENSOR_NAMES, fields_at=lambda loc: model_fields_at(Spec, loc))
    return f"{name}: {path}: {msg}"


def parse_spec(data, name: str) -> Spec:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise SynthError(f"{name}: <root>: a spec must be a mapping of fields, not {type(data).__name__}")
    try:
        return Spec.model_validate(data)
    except ValidationError as exc:
        raise SynthError(format_validation_error(name, exc)) from None


def load_spec(path: str | Path) -> Spec:
    path = Path(path)
    name = path.name
    if not path.is_file():
        raise SynthError(f"{path}: spec file not found")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise SynthError(f"{name}: {where}{problem}") from None
    except UnicodeDecodeError:
        raise SynthError(f"{name}: not a text file") from None
    return parse_spec(data, name)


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
