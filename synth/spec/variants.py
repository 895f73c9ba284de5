"""Domain-randomisation sweeps: one spec, several variants along chosen fields.

Two forms of ``sweep:``.

**Grid** (a mapping from dotted field paths to lists of values; the Cartesian product)::

    sweep:
      lighting.preset: [normal, dim, dark]
      materials.hue_jitter: [0.0, 0.05]

or, to make some axes vary together (*zipped*: equal-length lists, walked in step)::

    sweep: {mode: grid, axes: {lighting.intensity: [0.5, 1, 2], materials.hue_jitter: [0, 0.02, 0.05]},
            zip: [[lighting.intensity, materials.hue_jitter]]}

**Random** (``variants`` draws from ranges, with their own ``seed``)::

    sweep:
      mode: random
      variants: 24
      seed: 5
      axes:
        lighting.intensity: [0.3, 3.0]                 # uniform in [lo, hi]
        sensor.params.sigma_1m_mm: {log_uniform: [0.5, 4]}
        materials.hue_jitter: {choices: [0, 0.02, 0.05]}
      zip: [[lighting.intensity, sensor.params.sigma_1m_mm]]   # one draw u in [0, 1) drives both

An axis is ``[lo, hi]`` or ``{uniform: [lo, hi]}`` (uniform), ``{log_uniform: [lo, hi]}``
(uniform in log, ``lo > 0``) or ``{choices: [...]}`` (one of them, equally likely). A field whose
base value is an integer gets the drawn value rounded. Drawn floats are rounded to 6 significant
digits (the values in ``sweep.json`` are the values rendered). Zipped axes share one uniform
draw ``u``: a range maps it to ``lo + u (hi - lo)`` (or in log), choices take item
``floor(u n)`` (zipped choices need the same length). The draws come from
``numpy.random.default_rng(seed)`` in variant order, one ``u`` per axis group in the order the
axes are written, so the same sweep gives the same variants on every machine.

:func:`expand` returns the variants as fully validated specs, each named
``<variant index>_<field=value,...>``; a bad axis is refused with one line naming the axis and
the variant. ``synth generate`` renders each into a sub-folder of ``--out`` and writes
``sweep.json`` (see :mod:`render_farm.run_spec`). Variants keep the base seed, so they differ only in
the swept fields (sweep ``dataset.seed`` to vary the scenes too).
"""

from __future__ import annotations

import copy
import itertools
import math
import re

import numpy as np

from synth.errors import SynthError

MAX_VARIANTS = 1000
FORM_KEYS = {"mode", "variants", "seed", "axes", "zip"}


def set_path(data: dict, path: str, value, name: str) -> None:
    keys = path.split(".")
    node = data
    for i, k in enumerate(keys[:-1]):
        if not isinstance(node.get(k), dict):
            raise SynthError(f"{name}: sweep.{path}: no such field ({'.'.join(keys[:i + 1])} is not a section)")
        node = node[k]
    if keys[-1] not in node:
        raise SynthError(f"{name}: sweep.{path}: no such field")
    node[keys[-1]] = value


def get_path(data: dict, path: str):
    node = data
    for k in path.split("."):
        node = node[k]
    return node


def slug(v) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", str(v)).strip("-")[:24] or "x"


def is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def check_form(sweep: dict) -> None:
    """Structural checks of ``sweep:`` (raise ValueError; the schema names the field). The
    values themselves are checked per variant by :func:`expand`."""
    if not isinstance(sweep, dict) or not sweep:
        raise ValueError("needs at least one field")
    if "mode" not in sweep:                       # today's grid form: path -> values
        for path, values in sweep.items():
            if not isinstance(values, list) or not values:
                raise ValueError(f"{path}: needs at least one value (a list)")
            _check_path(path)
        _check_grid_size([len(v) for v in sweep.values()])
        return
    unknown = set(sweep) - FORM_KEYS
    if unknown:
        raise ValueError(f"{sorted(unknown)[0]}: unknown key (with mode, the keys are {sorted(FORM_KEYS)})")
    mode = sweep["mode"]
    if mode not in ("grid", "random"):
        raise ValueError(f"mode: must be grid or random, got {mode!r}")
    axes = sweep.get("axes")
    if not isinstance(axes, dict) or not axes:
        raise ValueError("axes: needs at least one field")
    for path, ax in axes.items():
        _check_path(path)
        if mode == "grid":
            if not isinstance(ax, list) or not ax:
                raise ValueError(f"axes.{path}: needs at least one value (a list)")
        else:
            _axis(path, ax)
    if mode == "random":
        n = sweep.get("variants")
        if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= MAX_VARIANTS:
            raise ValueError(f"variants: must be an integer in 1..{MAX_VARIANTS}, got {n!r}")
        s = sweep.get("seed", 0)
        if not isinstance(s, int) or isinstance(s, bool) or s < 0:
            raise ValueError(f"seed: must be an integer >= 0, got {s!r}")
    elif "variants" in sweep or "seed" in sweep:
        raise ValueError("variants/seed: only for mode: random (a grid's variants are its combinations)")
    groups = _groups(sweep)
    if mode == "grid":
        _check_grid_size([len(axes[g[0]]) for g in groups])


def _check_grid_size(lengths: list[int]) -> None:
    """A grid's variants are the product of its axes' lengths: bounded before any is made."""
    n = math.prod(lengths)
    if n > MAX_VARIANTS:
        raise ValueError(f"a grid of {' x '.join(map(str, lengths))} = {n} variants; at most {MAX_VARIANTS} "
                         f"(sweep fewer values, zip axes, or use mode: random with variants: N)")


def _check_path(path: str) -> None:
    if not isinstance(path, str) or not path or path.split(".")[0] in ("sweep", "version"):
        raise ValueError(f"{path}: cannot be swept")


def _axis(path: str, ax) -> tuple[str, list]:
    """(kind, parameters) of a random axis: ('uniform', [lo, hi]), ('log_uniform', [lo, hi]) or ('choices', [...])."""
    where = f"axes.{path}"
    if isinstance(ax, list):
        kind, p = "uniform", ax
    elif isinstance(ax, dict) and len(ax) == 1 and next(iter(ax)) in ("uniform", "log_uniform", "choices"):
        kind, p = next(iter(ax.items()))
    else:
        raise ValueError(f"{where}: give [lo, hi], {{uniform: [lo, hi]}}, {{log_uniform: [lo, hi]}} or "
                         f"{{choices: [...]}}, got {ax!r}")
    if kind == "choices":
        if not isinstance(p, list) or not p:
            raise ValueError(f"{where}: choices needs at least one value (a list)")
        return kind, p
    if not (isinstance(p, list) and len(p) == 2 and all(is_number(x) for x in p)):
        raise ValueError(f"{where}: a range is two finite numbers [lo, hi], got {p!r}")
    if p[0] > p[1]:
        raise ValueError(f"{where}: range [{p[0]}, {p[1]}] has lo > hi")
    if kind == "log_uniform" and p[0] <= 0:
        raise ValueError(f"{where}: log_uniform needs lo > 0, got {p[0]}")
    return kind, p


def _groups(sweep: dict) -> list[list[str]]:
    """Axis groups in written order: each zip group where its first axis is written, the rest alone."""
    axes = list(sweep["axes"])
    zips = sweep.get("zip") or []
    if not isinstance(zips, list) or not all(isinstance(g, list) and len(g) >= 2 for g in zips):
        raise ValueError("zip: a list of groups, each a list of two or more axis paths")
    seen: dict[str, int] = {}
    for gi, g in enumerate(zips):
        for p in g:
            if p not in sweep["axes"]:
                raise ValueError(f"zip: {p!r} is not one of the axes")
            if p in seen:
                raise ValueError(f"zip: {p!r} is in more than one group")
            seen[p] = gi
        if sweep["mode"] == "grid" and len({len(sweep["axes"][p]) for p in g}) > 1:
            raise ValueError(f"zip: {g} need the same number of values to walk in step")
        if sweep["mode"] == "random":
            kinds = [_axis(p, sweep["axes"][p]) for p in g]
            ch = [len(v) for k, v in kinds if k == "choices"]
            if len(set(ch)) > 1:
                raise ValueError(f"zip: the choices of {g} need the same length to vary together")
    out, done = [], set()
    for p in axes:
        if p in done:
            continue
        g = zips[seen[p]] if p in seen else [p]
        out.append(list(g))
        done.update(g)
    return out


def _round(v: float) -> float:
    return float(f"{v:.6g}")


def _draw(kind: str, p: list, u: float):
    if kind == "choices":
        return p[min(int(u * len(p)), len(p) - 1)]
    lo, hi = float(p[0]), float(p[1])
    if kind == "log_uniform":
        return _round(math.exp(math.log(lo) + u * (math.log(hi) - math.log(lo))))
    return _round(lo + u * (hi - lo))


def combinations(sweep: dict) -> list[dict]:
    """The swept values of every variant, in order (path -> value, in the order the axes are written)."""
    if "mode" not in sweep:
        sweep = {"mode": "grid", "axes": sweep}
    axes = sweep["axes"]
    groups = _groups(sweep)
    rows = []
    if sweep["mode"] == "grid":
        for combo in itertools.product(*(range(len(axes[g[0]])) for g in groups)):
            vals = {}
            for g, i in zip(groups, combo):
                for p in g:
                    vals[p] = axes[p][i]
            rows.append({p: vals[p] for p in axes})
        return rows
    rng = np.random.default_rng(sweep.get("seed", 0))
    kinds = {p: _axis(p, axes[p]) for p in axes}
    for _ in range(sweep["variants"]):
        vals = {}
        for g in groups:
            u = float(rng.random())
            for p in g:
                vals[p] = _draw(*kinds[p], u)
        rows.append({p: vals[p] for p in axes})
    return rows
