"""Sensor parameters: one pydantic model per sensor, part of the spec's schema.

Every sensor class names its parameter model (``Sensor.Params``); the spec's ``sensor`` field is
a tagged union of them selected by ``sensor.name`` (:mod:`synth.spec.schema`), so ``synth schema``
and ``synth/spec/README.md`` document every parameter with its unit and bounds, and a misspelt or
out-of-range parameter is the usual one-line error naming ``sensor.params.<field>``. The models
themselves are what the physics reads (``ToFParams``, ``RGBParams`` and their combinations): no
dict of defaults is copied into parameter classes.

Each parameter is declared as ``name: type = Field(default, bounds)`` with its description
(text, unit) in the docstring on the line below it (pydantic's ``use_attribute_docstrings``).

Numbers are strict (no ``"1.5"`` strings, no ``true`` for 1) and finite (no NaN/inf).
"""

from __future__ import annotations

import copy
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model

from synth.errors import SynthError, describe_validation_error, model_fields_at


class SensorParams(BaseModel):
    """Base of every sensor's parameter model: unknown keys are errors, numbers strict and finite."""

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True, allow_inf_nan=False,
                              use_attribute_docstrings=True)

    @classmethod
    def __pydantic_init_subclass__(cls, **kwargs):
        """Each parameter is documented by the docstring below it (``use_attribute_docstrings``);
        a docstring wrapped over several lines reads as one line in the schema."""
        super().__pydantic_init_subclass__(**kwargs)
        wrapped = [f for f in cls.model_fields.values() if f.description and "\n" in f.description]
        for f in wrapped:
            f.description = " ".join(f.description.split())
        if wrapped:
            cls.model_rebuild(force=True)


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
