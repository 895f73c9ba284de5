"""Running a spec into a folder, sweep or not: the library function behind ``synth generate``
(the CLI and the service call it; it returns typed results and prints nothing).

A spec without ``sweep:`` renders into ``out`` itself. A sweep renders each variant into its
own sub-folder of ``out`` and indexes them in ``sweep.json``; every variant is validated before
anything is written, and a rerun resumes every variant.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from synth.errors import SynthError
from synth.pipeline import RunSummary, check_spec, generate
from synth.spec import Spec
from synth.spec.sweeps import expand


@dataclass
class VariantRun:
    """One rendered dataset: the whole run (label ``""``) or one sweep variant."""

    label: str
    values: dict
    summary: RunSummary


@dataclass
class SpecRun:
    """What :func:`run_spec` did: one entry per dataset written (one, or one per sweep variant)."""

    out: Path
    sweep: bool
    runs: list[VariantRun] = field(default_factory=list)

    @property
    def written(self) -> int:
        return sum(r.summary.written for r in self.runs)

    @property
    def skipped(self) -> int:
        return sum(r.summary.skipped for r in self.runs)


def run_spec(spec: Spec, name: str, out: str | Path, frames: int | None = None, workers: int | None = None,
             progress: bool | Callable = True, on_variant: Callable[[str, dict], None] | None = None,
             on_run: Callable[[VariantRun], None] | None = None, **farm) -> SpecRun:
    """Render ``spec`` into ``out``; ``on_variant(label, values)`` is called before each sweep
    variant starts and ``on_run(run)`` after each dataset is written. ``progress``: True for the
    CLI bar or a callable receiving :class:`render_farm.job.Progress`; ``farm``: executor, address,
    batch, recycle_frames, memory_limit_mb, max_attempts, backoff_s (see :func:`synth.pipeline.generate`)."""
    if frames is not None and frames < 1:
        raise SynthError("--frames: must be >= 1")
    if workers is not None and workers < 1:
        raise SynthError("--workers: must be >= 1")
    out = Path(out)
    variants = expand(spec, name)
    result = SpecRun(out=out, sweep=bool(variants))
    if not variants:
        run = VariantRun("", {}, generate(spec, name, out, frames=frames, workers=workers, progress=progress,
                                            **farm))
        result.runs.append(run)
        if on_run:
            on_run(run)
        return result
    for _, _, v in variants:      # every variant is checked before anything is written
        check_spec(v, name)
    from synth.dataset.io import ensure_dir
    from synth.dataset.layout import holds_run, holds_sweep, write_sweep_index
    if holds_run(out) or (out.is_dir() and not holds_sweep(out) and any(out.iterdir())):
        raise SynthError(f"{out}: holds other output; a sweep needs an empty folder or its own earlier sweep")
    ensure_dir(out)
    index = [{"variant": label, "values": values, "folder": label} for label, values, _ in variants]
    write_sweep_index(out, name, index)
    for label, values, v in variants:
        if on_variant:
            on_variant(label, values)
        run = VariantRun(label, values, generate(v, name, out / label, frames=frames, workers=workers,
                                                 progress=progress, **farm))
        result.runs.append(run)
        if on_run:
            on_run(run)
    return result
