"""A job's entry point for the CLI and library callers: :func:`generate` (one dataset) and
:func:`generate_parts` (the variants of a sweep as one job), with the CLI's progress bar."""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Callable

from tqdm import tqdm

from render_farm.job import Part, RunSummary, run_parts
from render_farm.preflight import available_memory_mb, worker_memory_mb, workers_that_fit
from synth.sampling.frame import camera_from_spec
from synth.spec import Spec


def generate(spec: Spec, name: str, out: str | Path, frames: int | None = None, workers: int | None = None,
             progress: bool | Callable | None = True, executor: str = "local", address: str | None = None,
             **options) -> RunSummary:
    """Render ``spec`` into ``out`` (resuming what is there). ``progress``: True for the CLI's bar
    on stderr, a callable to receive :class:`render_farm.job.Progress` after each change, or
    False/None. ``options``: batch, max_attempts, backoff_s, recycle_frames, memory_limit_mb
    (see :func:`render_farm.job.run_parts`). Quarantined tasks are in the summary (not raised)."""
    return generate_parts(name, [Part("", spec, Path(out))], out, frames, workers, progress, executor, address,
                          **options)[""]


def generate_parts(name: str, parts: list, root: str | Path, frames: int | None = None, workers: int | None = None,
                   progress: bool | Callable | None = True, executor: str = "local", address: str | None = None,
                   on_part_done: Callable | None = None, **options) -> dict:
    """:func:`generate` for one job of several datasets (:class:`render_farm.job.Part`, e.g. the
    variants of a sweep; the ledger in ``root``): label -> RunSummary."""
    if executor == "local":        # local workers share this machine's memory (the largest variant decides)
        need = []
        for p in parts:
            cam = camera_from_spec(p.spec.camera)
            need.append((workers_that_fit(p.spec, name, cam, workers), p.spec, cam))
        fit, spec, cam = min(need, key=lambda x: x[0])
        if fit < (workers or os.cpu_count() or 1):
            print(f"synth: note: {cam.width}x{cam.height} needs about {worker_memory_mb(spec, cam) / 1024:.1f} GB per "
                  f"worker; running {fit} worker(s) ({available_memory_mb() / 1024:.1f} GB available)", file=sys.stderr)
            workers = fit
    callback = progress if callable(progress) else (ProgressBar() if progress else None)
    try:
        return run_parts(name, parts, Path(root), frames=frames, workers=workers, executor=executor, address=address,
                         progress=callback, on_part_done=on_part_done, **options)
    finally:
        if isinstance(callback, ProgressBar):
            callback.close()


class ProgressBar:
    """The CLI's consumer of progress: a tqdm bar on stderr."""

    def __init__(self):
        self.bar = None

    def __call__(self, p) -> None:
        if self.bar is None:
            self.bar = tqdm(total=p.total, initial=p.done, unit="frame", dynamic_ncols=True, file=sys.stderr,
                            smoothing=0.1, bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} "
                                                      "[{elapsed}<{remaining}, {rate_fmt}]{postfix}")
        if p.done > self.bar.n:
            self.bar.update(p.done - self.bar.n)
        post = f"{p.workers} workers" + (f", {p.failed_tasks} retrying" if p.failed_tasks else "") + \
            (f", {p.quarantined} quarantined" if p.quarantined else "")
        self.bar.set_postfix_str(post, refresh=False)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
