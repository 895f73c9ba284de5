"""Parameter validation shared by the sensor models: defaults in, overrides checked by type."""

from __future__ import annotations

from typing import Any

from synth.errors import SynthError


def _check(key: str, value: Any, default: Any, kind: type | tuple | None):
    where = f"sensor.params.{key}"
    if kind is None:
        kind = type(default) if default is not None else float
    if kind is bool:
        if not isinstance(value, bool):
            raise SynthError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind in (int, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise SynthError(f"{where}: expected a number, got {value!r}")
        return kind(value) if kind is float or float(value).is_integer() else \
            _fail(where, f"expected an integer, got {value!r}")
    if kind is str:
        if not isinstance(value, str):
            raise SynthError(f"{where}: expected a string, got {value!r}")
        return value
    if kind == "vec3":
        if not (isinstance(value, (list, tuple)) and len(value) == 3 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
            raise SynthError(f"{where}: expected a list of 3 numbers, got {value!r}")
        return [float(v) for v in value]
    if kind == "mat3":
        flat = [v for row in value for v in (row if isinstance(row, (list, tuple)) else [row])] \
            if isinstance(value, (list, tuple)) else None
        if not (flat and len(flat) == 9 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in flat)):
            raise SynthError(f"{where}: expected a 3x3 rotation (9 numbers), got {value!r}")
        return [float(v) for v in flat]
    if kind == "dict":
        if not isinstance(value, dict):
            raise SynthError(f"{where}: expected a mapping, got {value!r}")
        return value
    return value


def _fail(where, msg):
    raise SynthError(f"{where}: {msg}")


def resolve(defaults: dict[str, Any], kinds: dict[str, Any], params: dict[str, Any],
            positive: tuple[str, ...] = (), unit: tuple[str, ...] = ()) -> dict[str, Any]:
    out = dict(defaults)
    for key, value in params.items():
        if key not in defaults:
            raise SynthError(f"sensor.params.{key}: unknown parameter (known: {', '.join(sorted(defaults))})")
        if value is None and (defaults[key] is None or kinds.get(key) in ("vec3", "mat3")):
            out[key] = None
            continue
        out[key] = _check(key, value, defaults[key], kinds.get(key))
    for key in positive:
        if out.get(key) is not None and out[key] <= 0:
            raise SynthError(f"sensor.params.{key}: must be > 0, got {out[key]!r}")
    for key in unit:
        if out.get(key) is not None and not 0 <= out[key] <= 1:
            raise SynthError(f"sensor.params.{key}: must be within 0..1, got {out[key]!r}")
    return out
