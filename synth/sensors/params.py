"""Sensor parameters: one pydantic model per sensor, part of the spec's schema.

Every sensor class names its parameter model (``Sensor.Params``); the spec's ``sensor`` field is
a tagged union of them selected by ``sensor.name`` (:mod:`synth.spec.schema`), so ``synth schema``
and ``synth/spec/README.md`` document every parameter with its unit and bounds, and a misspelt or
out-of-range parameter is the usual one-line error naming ``sensor.params.<field>``. The models
themselves are what the physics reads (``ToFParams``, ``RGBParams`` and their combinations): no
dict of defaults is copied into parameter classes.

Each parameter is declared as ``name: type = Field(default, bounds)`` with its description
(text, unit) in the docstring on the line below it. The docstrings are read here, from one parse of
the module's source, rather than by pydantic's ``use_attribute_docstrings``: that re-parses the
whole module once per class and cost every synth process (CLI, worker, actor) 0.4 s at import.

Numbers are strict (no ``"1.5"`` strings, no ``true`` for 1) and finite (no NaN/inf).
"""

from __future__ import annotations

import ast
import copy
import functools
import inspect
import sys
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from synth.errors import SynthError, describe_validation_error, model_fields_at


class SensorParams(BaseModel):
    """Base of every sensor's parameter model: unknown keys are errors, numbers strict and finite."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False)

    def __init_subclass__(cls, **kwargs):
        """Each parameter is documented by the docstring below it; a docstring wrapped over several
        lines reads as one line in the schema. Runs before pydantic collects the fields."""
        docs = _attribute_docstrings(cls)
        for name in cls.__dict__.get("__annotations__", {}):
            doc = docs.get(name)
            if doc is None or name.startswith("_"):
                continue
            value = cls.__dict__.get(name, PydanticUndefined)
            if isinstance(value, FieldInfo):
                if value.description is None:
                    setattr(cls, name, FieldInfo.merge_field_infos(value, description=doc))
            else:
                setattr(cls, name, Field(default=value, description=doc))
        super().__init_subclass__(**kwargs)


@functools.lru_cache(maxsize=None)
def _module_classes(filename: str) -> dict[str, ast.ClassDef]:
    """The classes of one source file by qualified name (parsed once per file)."""
    try:
        with open(filename, encoding="utf-8") as f:
            tree = ast.parse(f.read(), filename)
    except (OSError, SyntaxError):
        return {}
    found: dict[str, ast.ClassDef] = {}

    def walk(body, prefix):
        for node in body:
            if isinstance(node, ast.ClassDef):
                found[prefix + node.name] = node
                walk(node.body, prefix + node.name + ".")
    walk(tree.body, "")
    return found


def _attribute_docstrings(cls) -> dict[str, str]:
    """``{field: text}`` for each ``name: type = ...`` followed by a string literal in ``cls``'s body;
    nothing for a class without source (made by :func:`with_defaults`)."""
    module = sys.modules.get(cls.__module__)
    try:
        filename = inspect.getsourcefile(module) if module is not None else None
    except TypeError:
        filename = None
    node = _module_classes(filename).get(cls.__qualname__) if filename else None
    if node is None:
        return {}
    docs: dict[str, str] = {}
    for stmt, after in zip(node.body, node.body[1:]):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)):
            docs[stmt.target.id] = " ".join(inspect.cleandoc(after.value.value).split())
    return docs


def lax(**kw):
    """A Field that accepts lists and tuples alike (strict mode would take only lists)."""
    return Field(strict=False, **kw)


def with_defaults(base: type[SensorParams], name: str, doc: str | None = None, **defaults) -> type[SensorParams]:
    """A subclass of ``base`` whose named fields have other defaults (same type, bounds and text),
    e.g. the per-mode ranges of the Azure Kinect."""
    fields: dict[str, Any] = {}
    for key, value in defaults.items():
        info = copy.copy(base.model_fields[key])
        info.default = value
        fields[key] = (base.model_fields[key].annotation, info)
    model = create_model(name, __base__=base, __module__=base.__module__, **fields)
    model.__doc__ = doc or base.__doc__
    return model


def validate_params(model: type[SensorParams], params: SensorParams | dict | None) -> SensorParams:
    """A parameter model from a mapping (or the model itself), errors as ``sensor.params.<field>: ...``."""
    if isinstance(params, model):
        return params
    if isinstance(params, BaseModel):
        params = params.model_dump(exclude_unset=True)
    try:
        return model.model_validate(params or {})
    except ValidationError as exc:
        path, msg = describe_validation_error(exc, fields_at=lambda loc: model_fields_at(model, loc))
        raise SynthError(f"sensor.params.{path}: {msg}" if path != "<root>" else f"sensor.params: {msg}") from None
