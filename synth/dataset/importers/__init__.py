"""Real annotated captures into the unified layout (``synth import``): BOP, YCB-Video and
DTTD-style mocap captures, written through the same FrameRecord and writer as generated frames.
See README.md beside this file."""

from __future__ import annotations

from pathlib import Path

from synth.dataset.importers.common import ImportOptions, format_table, import_frames, summarise
from synth.errors import SynthError

FORMATS = ("bop", "ycbv", "capture")


def frame_selector(text: str | None):
    """``--frames``: N (the first N), A:B or A:B:STEP (a slice of the source's frame order)."""
    if text is None:
        return lambda items: list(items)
    try:
        parts = [int(p) if p else None for p in str(text).split(":")]
    except ValueError:
        raise SynthError(f"--frames: {text!r} is not N, A:B or A:B:STEP") from None
    if len(parts) == 1:
        if parts[0] is None or parts[0] < 1:
            raise SynthError("--frames: must be >= 1")
        return lambda items: list(items)[: parts[0]]
    if len(parts) > 3 or (len(parts) == 3 and parts[2] is not None and parts[2] < 1):
        raise SynthError(f"--frames: {text!r} is not N, A:B or A:B:STEP")
    return lambda items: list(items)[slice(*parts)]


def run_import(fmt: str, source: Path, out: Path, models: Path | None = None, frames: str | None = None,
               opts: ImportOptions | None = None, progress=None, split: str | None = None,
               sensor: str | None = None) -> dict:
    """Import ``source`` into ``out``; returns the per-object rows, flagged frames, warnings and
    extras. ``sensor`` names the capture's depth sensor (else the source's known one; ``synth
    check`` takes its tolerance from it); ``split`` picks a BOP dataset root's split."""
    from synth.dataset.tolerance import import_sensor
    opts = opts or ImportOptions()
    select = frame_selector(frames)
    extras: dict = {}
    warnings: list[str] = []
    user_warn = opts.warn

    def warn(line: str) -> None:
        warnings.append(line)
        if callable(user_warn):
            user_warn(line)
    opts.warn = warn
    if split is not None and fmt != "bop":
        raise SynthError(f"--split: only for bop (a BOP dataset root's split), not {fmt}")
    if fmt == "bop":
        from synth.dataset.importers import bop
        it, mods, fp = bop.open_source(Path(source), models, select, split)
        opts.camera_name = opts.camera_name if opts.camera_name != "imported" else "bop"
    elif fmt == "ycbv":
        from synth.dataset.importers import ycbv
        it, mods, fp = ycbv.open_source(Path(source), models, select)
        opts.camera_name = opts.camera_name if opts.camera_name != "imported" else "ycbv"
    elif fmt == "capture":
        from synth.dataset.importers import capture
        it, mods, fp, extras = capture.open_source(Path(source), models, select, opts.backend)
        opts.camera_name = opts.camera_name if opts.camera_name != "imported" else extras["camera_name"]
    else:
        raise SynthError(f"import: unknown format {fmt!r} (choose from {', '.join(FORMATS)})")
    fp = dict(fp, visib_delta_mm=opts.visib_delta_mm, refine=opts.refine)
    fp["sensor"], fp["sensor_from"] = import_sensor(fmt, sensor, fp)
    if callable(progress) and hasattr(progress, "start"):
        progress.start(fp["frames"])
    quality = import_frames(it, mods, Path(out), opts, fp, progress)
    rows, flagged = summarise(quality, {m.id: m.name for m in mods.values()})
    opts.warn = user_warn
    return {"frames": len(quality), "objects": rows, "flagged": flagged, "warnings": warnings,
            "sensor": fp["sensor"], "sensor_from": fp["sensor_from"], **extras}


__all__ = ["FORMATS", "ImportOptions", "run_import", "format_table", "frame_selector"]
