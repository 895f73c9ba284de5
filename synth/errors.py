"""User-facing errors: one line, naming the file and the field, exit code 2."""

from __future__ import annotations

import difflib


class SynthError(Exception):
    """An error caused by the user's input (spec, asset, path, mesh).

    The message is a single line that names the file and, where it applies, the field.
    The CLI prints it without a traceback and exits with code 2.
    """

    exit_code = 2

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))


class ConnectionLost(SynthError):
    """A server could not be reached or dropped the connection (it may be restarting): what a
    client raises and a stream retries (synth.client, synth.stream)."""


_MESSAGES = {
    "extra_forbidden": "unknown field",
    "missing": "required field missing",
}
# Error types whose message reads better with the offending value after it.
_WITH_INPUT = ("greater_than", "greater_than_equal", "less_than", "less_than_equal", "finite_number",
               "float_type", "float_parsing", "int_type", "int_parsing", "int_from_float", "bool_type",
               "bool_parsing", "string_type", "literal_error", "list_type", "tuple_type", "dict_type")


def field_path(loc, skip: frozenset[str] = frozenset()) -> str:
    """``('objects', 2, 'count')`` -> ``objects[2].count``, without the branch names pydantic puts
    into locations inside unions (and without the tags named in ``skip``)."""
    out = ""
    for part in loc:
        if isinstance(part, int):
            out += f"[{part}]"
        elif part in skip or "[" in str(part) or str(part).startswith("function-"):
            continue
        else:
            out += ("." if out else "") + str(part)
    return out or "<root>"


def _short(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def describe_validation_error(exc, skip: frozenset[str] = frozenset(), fields_at=None) -> tuple[str, str]:
    """(field path, one-line message) for the first error of a pydantic ``ValidationError``.
    ``fields_at(loc)`` may return the field names valid where an unknown key was found, for a
    "did you mean" hint."""
    errors = exc.errors(include_url=False)
    err = errors[0]
    msg = _MESSAGES.get(err["type"], err["msg"])
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    msg = msg[0].lower() + msg[1:] if msg else msg
    loc = err["loc"]
    if err["type"] == "union_tag_invalid":       # a tagged union's tag (e.g. sensor.name)
        ctx = err.get("ctx", {})
        key = str(ctx.get("discriminator", "name")).strip("'")
        what = next((str(p) for p in reversed(loc) if isinstance(p, str)), key)
        msg = f"unknown {what} {ctx.get('tag')!r} (choose from {str(ctx.get('expected_tags', '')).replace(chr(39), '')})"
        loc = tuple(loc) + (key,)
    if err["type"] in _WITH_INPUT and "input" in err:
        msg += f", got {_short(err['input'])}"
    if err["type"] == "extra_forbidden" and fields_at is not None:
        known = fields_at(err["loc"][:-1]) or []
        close = difflib.get_close_matches(str(err["loc"][-1]), known, n=1)
        if close:
            msg += f" (did you mean {close[0]}?)"
    import re
    distinct = {(re.sub(r"\[\d+\]$", "", field_path(e["loc"], skip)), e["type"]) for e in errors}
    more = len(distinct) - 1
    tail = f" (and {more} more error{'s' if more > 1 else ''})" if more else ""
    return field_path(loc, skip), msg + tail


def model_fields_at(model, loc) -> list[str]:
    """Field names of the pydantic model(s) found at ``loc`` inside ``model`` (through lists,
    optionals and tagged unions); used for "did you mean" hints."""
    from typing import get_args

    from pydantic import BaseModel

    def models_in(ann):
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            return [ann]
        return [m for a in get_args(ann) for m in models_in(a)]

    cur = [model]
    for part in loc:
        if isinstance(part, int):
            continue
        nxt = [m for c in cur if part in c.model_fields for m in models_in(c.model_fields[part].annotation)]
        if not nxt:    # a union's tag: keep the branch it names
            nxt = [c for c in cur if "name" in c.model_fields
                   and part in (c.model_fields["name"].default, *get_args(c.model_fields["name"].annotation))] or cur
        cur = nxt
    return sorted({n for m in cur for n in m.model_fields})
