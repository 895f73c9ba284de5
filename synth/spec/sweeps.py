"""Domain-randomisation sweeps: one spec, several variants along chosen fields.

A spec may carry ``sweep:``, a mapping from dotted field paths to lists of values::

    sweep:
      lighting.preset: [normal, dim, dark]
      materials.hue_jitter: [0.0, 0.05]

:func:`expand` returns the Cartesian product of those values as fully validated specs (six
here), each named ``<variant index>_<field=value,...>``; ``synth generate`` renders each into a
sub-folder of ``--out`` and writes ``sweep.json``, an index of the variants and their values.
Variants keep the base seed, so they differ only in the swept fields.
"""

from __future__ import annotations

import copy
import itertools
import re

from synth.errors import SynthError
from synth.spec.load import parse_spec
from synth.spec.schema import Spec


def _set(data: dict, path: str, value, name: str) -> None:
    keys = path.split(".")
    node = data
    for i, k in enumerate(keys[:-1]):
        if not isinstance(node.get(k), dict):
            raise SynthError(f"{name}: sweep.{path}: no such field ({'.'.join(keys[:i + 1])} is not a section)")
        node = node[k]
    if keys[-1] not in node:
        raise SynthError(f"{name}: sweep.{path}: no such field")
    node[keys[-1]] = value


def _slug(v) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", str(v)).strip("-")[:24] or "x"


def expand(spec: Spec, name: str) -> list[tuple[str, dict, Spec]]:
    """(variant name, swept values, spec) for every combination; [] without a sweep."""
    if not spec.sweep:
        return []
    base = spec.model_dump(mode="json")
    base["sweep"] = None
    paths = list(spec.sweep)
    out = []
    for k, combo in enumerate(itertools.product(*(spec.sweep[p] for p in paths))):
        data = copy.deepcopy(base)
        for p, v in zip(paths, combo):
            _set(data, p, v, name)
        try:
            variant = parse_spec(data, name)
        except SynthError as exc:
            where = ", ".join(f"{p}={v!r}" for p, v in zip(paths, combo))
            raise SynthError(f"{exc} (in sweep variant {k}: {where})") from None
        label = f"{k:03d}_" + ",".join(f"{p.split('.')[-1]}={_slug(v)}" for p, v in zip(paths, combo))
        out.append((label, dict(zip(paths, combo)), variant))
    return out
