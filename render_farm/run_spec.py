"""Running a spec into a folder, sweep or not: the library function behind ``synth generate``
(the CLI and the service call it; it returns typed results and prints nothing).

A spec without ``sweep:`` renders into ``out`` itself. A sweep renders each variant into its
own sub-folder of ``out`` and indexes them in ``sweep.json`` (per variant: values, folder, frame
counts, timings, summary statistics, contact sheet); ``sheets/<variant>.png`` is each variant's
contact sheet and ``overview.png`` has a row per variant labelled with its values. Every variant
is validated before anything is written.

All variants of a sweep are one farm job (:func:`render_farm.job.run_parts`): one ledger in
``out`` (``synth_ledger.sqlite``; every task and frame names its variant), one executor start
(Ray starts once), workers shared by every variant. Each variant's folder is finalised - a
complete dataset - and its ``sweep.json`` record written as soon as its frames are done; a
rerun resumes every variant together.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from render_farm.job import Part, RunSummary
from render_farm.preflight import check_spec
from render_farm.run import generate, generate_parts
from render_farm.status import read_status, read_variants
from synth.dataset.compare import dataset_stats
from synth.fileio import atomic_write_bytes, ensure_dir
from synth.dataset.layout import DTTDReader, holds_run, holds_sweep, read_sweep_index, write_sweep_index
from synth.errors import SynthError
from synth.preview import dataset_contact_sheet, dataset_tiles
from synth.spec import Spec
from synth.spec.load import expand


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
             on_run: Callable[[VariantRun], None] | None = None, sheets: bool = True, **farm) -> SpecRun:
    """Render ``spec`` into ``out``; ``on_variant(label, values)`` is called before each sweep
    variant starts and ``on_run(run)`` after each dataset is written. ``progress``: True for the
    CLI bar or a callable receiving :class:`render_farm.job.Progress`; ``farm``: executor, address,
    batch, recycle_frames, memory_limit_mb, max_attempts, backoff_s (see :func:`render_farm.run.generate`).
    A sweep's ``sweep.json`` gets each variant's record (:func:`variant_record`) as it finishes;
    ``sheets``: a contact sheet per variant (``sheets/``) and ``overview.png`` (a row per variant)."""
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
    if holds_run(out) or (out.is_dir() and not holds_sweep(out) and any(out.iterdir())):
        raise SynthError(f"{out}: holds other output; a sweep needs an empty folder or its own earlier sweep")
    ensure_dir(out)
    entries = {label: {"variant": label, "values": values, "folder": label} for label, values, _ in variants}
    if holds_sweep(out):                          # a rerun keeps what the last run recorded until redone
        for e in read_sweep_index(out).get("variants", []):
            if e.get("variant") in entries and e.get("values") == entries[e["variant"]]["values"]:
                entries[e["variant"]] = e
    write_sweep_index(out, name, list(entries.values()))
    values_of = {label: values for label, values, _ in variants}
    if on_variant:
        for label, values, _ in variants:
            on_variant(label, values)
    t0 = time.time()
    runs: dict[str, VariantRun] = {}

    def done(part) -> None:
        """A variant's frames are settled and its folder finalised: its record, its sheet."""
        label, values = part.label, values_of[part.label]
        run = VariantRun(label, values, part.summary)
        prev = entries[label]
        entries[label] = variant_record(label, values, out / label, run.summary, time.time() - t0, sheets)
        if not run.summary.written and "timing" in prev:      # a resume with nothing to do keeps the render's timings
            entries[label]["timing"] = prev["timing"]
            entries[label]["frames"]["written"] = prev["frames"]["written"]
            entries[label]["frames"]["skipped"] = prev["frames"]["skipped"]
        job = {"executor": run.summary.executor, "workers": run.summary.workers,
               "startup_s": round(run.summary.startup_s, 3), "ledger": "synth_ledger.sqlite"}
        write_sweep_index(out, name, list(entries.values()), job=job, timing_basis=TIMING_BASIS)
        runs[label] = run
        if on_run:
            on_run(run)

    parts = [Part(label, v, out / label) for label, _, v in variants]
    generate_parts(name, parts, out, frames=frames, workers=workers, progress=progress, on_part_done=done, **farm)
    result.runs.extend(runs[label] for label, _, _ in variants if label in runs)
    if sheets:
        overview_sheet(out, list(entries.values()), out / OVERVIEW)
    return result


OVERVIEW = "overview.png"
SHEETS = "sheets"


# What a variant's "timing" in sweep.json measures (the variants are one job sharing workers).
TIMING_BASIS = ("render_s: wall seconds from the variant's first task starting to its last task ending (variants "
                "overlap at their boundaries; the job's start-up, e.g. Ray's, is job.startup_s, paid once); "
                "worker_s: the summed time workers spent on its tasks; frames_per_s: written / render_s; "
                "wall_s: from the sweep's start until its record was written (statistics and sheet included)")


def variant_record(label: str, values: dict, folder: Path, s: RunSummary, wall_s: float, sheets: bool = True,
                   stat_frames: int = 20) -> dict:
    """A variant's entry in ``sweep.json``: values, folder, frame counts, timings (see
    :data:`TIMING_BASIS`), summary statistics (over up to ``stat_frames`` frames spread over the
    set, :func:`synth.dataset.compare.dataset_stats`) and its contact sheet (``sheets/<label>.png``)."""
    r = DTTDReader(folder)
    complete = sum(len(r.frames(sc)) for sc in r.scenes())
    rec = {"variant": label, "values": values, "folder": label,
           "frames": {"complete": complete, "written": s.written, "skipped": s.skipped,
                      "quarantined": sum(len(q["frames"]) for q in s.quarantined)},
           "timing": {"wall_s": round(wall_s, 3), "render_s": round(s.seconds, 3), "worker_s": round(s.worker_s, 3),
                      "frames_per_s": round(s.written / s.seconds, 4) if s.seconds > 0 and s.written else 0.0,
                      "stage_ms": {k: round(v, 2) for k, v in s.stage_ms.items()},
                      "executor": s.executor, "workers": s.workers, "job_startup_s": round(s.startup_s, 3)},
           "summary": None, "sheet": None}
    if complete:
        st = dataset_stats(folder, stat_frames)
        rec["summary"] = {
            "frames": st["frames"],
            "visibility": {k: st["visibility"][k] for k in ("instances", "visible_pixels_median",
                                                            "visible_fraction_median")},
            "depth_validity": st["depth_validity"]["overall"],
            "plane_noise_mm": st["plane_noise"]["median_mm"],
            "colour": {k: st["colour"][k] for k in ("objects_mean", "objects_std", "background_mean",
                                                    "background_std")}}
        if sheets:
            dataset_contact_sheet(folder, folder.parent / SHEETS / f"{label}.png")
            rec["sheet"] = f"{SHEETS}/{label}.png"
    return rec


def overview_sheet(out: Path, entries: list[dict], path: Path, per_row: int = 4, tile_w: int = 240) -> int:
    """One PNG with a row per variant: its values, then ``per_row`` frames (the same scene/frame
    positions in every variant) with labels and pose axes. Returns the number of rows drawn."""
    rows = []
    for e in entries:
        folder = out / e["folder"]
        if not folder.is_dir():
            continue
        r = DTTDReader(folder)
        frames = [(sc, f) for sc in r.scenes() for f in r.frames(sc)]
        if not frames:
            continue
        tiles = dataset_tiles(r, frames, per_row, tile_w)
        h = tiles[0].shape[0]
        tiles = [t if t.shape[0] == h else cv2.resize(t, (tile_w, h)) for t in tiles]
        while len(tiles) < per_row:
            tiles.append(np.zeros_like(tiles[0]))
        text = [e["variant"][:3]] + [f"{k.split('.')[-1]}={v}" for k, v in e["values"].items()]
        panel = np.full((h, 300, 3), 32, np.uint8)
        for j, line in enumerate(text):
            cv2.putText(panel, line[:34], (8, 22 + 20 * j), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                        cv2.LINE_AA)
        row = np.hstack([panel] + tiles)
        row[-2:] = 255                              # a white line between rows
        rows.append(row)
    if not rows:
        return 0
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    ok, buf = cv2.imencode(".png", np.vstack(rows)[:, :, ::-1])
    atomic_write_bytes(path, buf.tobytes())
    return len(rows)


def sweep_status(out: Path) -> dict:
    """``synth status SWEEP_DIR``: each variant's progress (state, frames done/planned, rate,
    failed tasks) from the sweep's one ledger (read-only); a sweep written before variants
    shared one job falls back to each variant's own ledger."""
    index = read_sweep_index(out)["variants"]
    job = read_variants(Path(out))
    if job is not None:
        by_label = {r["variant"]: r for r in job.pop("variants")}
        progress = [by_label.get(e["variant"]) for e in index]
    else:
        progress = []
        for e in index:
            try:
                progress.append(read_status(Path(out) / e["folder"]))
            except SynthError:                        # not started yet (no folder or no ledger)
                progress.append(None)
    rows = [_variant_row(e, p or {}) for e, p in zip(index, progress)]
    finished = sum(r["state"] == "done" and r["done"] == r["planned"] for r in rows)
    return {"folder": str(out), "job": job, "variants": rows, "complete": finished, "total": len(rows)}


def _variant_row(e: dict, st: dict) -> dict:
    """A variant's status row from its ``sweep.json`` entry and its progress (the sweep's ledger's
    row for it, or its own ledger's status; empty: not started)."""
    failures = st.get("failures", [])
    return {"variant": e["variant"], "values": e["values"], "folder": e["folder"],
            "state": st.get("state", "pending"), "done": st.get("done", 0), "planned": st.get("planned"),
            "written": st.get("written", 0), "frames_per_s": st.get("frames_per_s", 0.0),
            "worker_s": st.get("worker_s", 0.0), "failures": len(failures),
            "quarantined": [f for f in failures if f["state"] == "quarantined"]}


def format_sweep_status(st: dict) -> str:
    job = st.get("job")
    head = f"{st['folder']}: sweep of {st['total']} variants, {st['complete']} complete"
    if job:
        head += (f"; one job: run {job['run']} {job['state']} ({job['executor']}, {job['workers'] or 0} workers; "
                 f"coordinator pid {job['coordinator']['pid']} on {job['coordinator']['host']})")
    lines = [head]
    for r in st["variants"]:
        planned = "?" if r["planned"] is None else r["planned"]
        lines.append(f"  {r['variant']}: {r['state']} {r['done']}/{planned} frames"
                     + (f", {r['frames_per_s']:.2f} frames/s" if r["state"] == "running" else "")
                     + (f", {r['failures']} failed task(s)" if r["failures"] else ""))
        for q in r.get("quarantined", []):
            lines.append(f"    QUARANTINED {q['scene_name']} frames {q['frames'][0]}-{q['frames'][-1]} after "
                         f"{q['attempts']} attempt(s): {q['error']}")
    return "\n".join(lines)
