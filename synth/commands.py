"""Sub-commands for the main job: validate, schema, generate, status, preview, info."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from synth.errors import SynthError


def _load(args, **overrides):
    from synth.spec import load_spec, with_overrides
    spec = load_spec(args.spec)
    if overrides:
        spec = with_overrides(spec, Path(args.spec).name, **overrides)
    return spec


def cmd_validate(args) -> int:
    from render_farm.preflight import check_spec
    spec = _load(args)
    name = Path(args.spec).name
    lib, sampler = check_spec(spec, name)
    from synth.spec.load import expand
    variants = expand(spec, name)
    for _, _, v in variants:
        check_spec(v, name)
    d = spec.dataset
    cam = sampler.camera
    print(f"{name}: ok - {d.scenes} scenes x {d.frames_per_scene} frames = {d.scenes * d.frames_per_scene} frames, "
          f"{cam.width}x{cam.height} {'pinhole' if cam.is_pinhole else 'distorted'}, "
          f"{len(lib)} assets, placement {spec.placement.mode}, camera {spec.camera_motion.mode}, "
          f"backend {spec.backend}, sensor {spec.sensor.name}"
          + (f"; sweep of {len(variants)} variants" if variants else ""))
    return 0


def cmd_schema(args) -> int:
    from synth.spec.schema import Spec
    if args.markdown:
        from synth.spec.reference import markdown
        text = markdown().rstrip("\n")
    else:
        text = json.dumps(Spec.model_json_schema(), indent=1)
    if args.out:
        out = Path(args.out)
        if out.is_dir():
            raise SynthError(f"--out: {out} is a folder; give the path of a file to write")
        if not out.parent.is_dir():
            raise SynthError(f"--out: folder {out.parent} does not exist")
        from synth.fileio import atomic_write_text
        atomic_write_text(out, text + "\n")
    else:
        print(text)
    return 0


def cmd_generate(args) -> int:
    from render_farm.run_spec import run_spec
    spec = _load(args, scenes=args.scenes, seed=args.seed, backend=args.backend, sensor=args.sensor)
    for flag in ("batch", "recycle_frames", "max_attempts"):
        if getattr(args, flag) is not None and getattr(args, flag) < 1:
            raise SynthError(f"--{flag.replace('_', '-')}: must be >= 1")
    farm = dict(executor=args.executor, address=args.address, batch=args.batch, recycle_frames=args.recycle_frames,
                memory_limit_mb=args.memory_limit_mb, max_attempts=args.max_attempts or 3)

    def announce(label, values):
        print(f"synth: sweep variant {label}: " + ", ".join(f"{k}={val!r}" for k, val in values.items()))

    notice = None
    if args.executor == "local":                 # a Ray node warms its own caches before it takes tasks
        from render_farm.warm import compile_notice, missing_kernels
        notice = compile_notice(missing_kernels())
        if notice:
            import sys
            print(notice, file=sys.stderr, flush=True)
    status = []
    run_spec(spec, Path(args.spec).name, args.out, frames=args.frames, workers=args.workers,
             progress=not args.quiet, on_variant=announce, on_run=lambda run: status.append(_report(run.summary)),
             **farm)
    if notice and not any(status):
        from render_farm.warm import note_unused
        note_unused()                            # what this run left uncompiled is off its path
    return max(status, default=0)


def _report(s) -> int:
    """The summary line; quarantined tasks listed on stderr and exit status 1. Written through
    tqdm so that a sweep's per-variant lines, which arrive while the job's bar is drawn, stand on
    lines of their own."""
    import sys

    from tqdm import tqdm
    fps = s.written / s.seconds if s.seconds > 0 and s.written else 0.0
    stages = ", ".join(f"{k} {v:.1f}" for k, v in s.stage_ms.items())
    where = (f" on {s.workers} {s.executor} workers" + (f" ({len(s.hosts)} hosts)" if len(s.hosts) > 1 else "")
             + f", first up after {s.startup_s:.1f} s") if s.workers else ""
    tqdm.write(f"synth: wrote {s.written} frames ({s.skipped} already complete) to {s.out} in {s.seconds:.1f} s"
               f" = {fps:.2f} frames/s{where}" + (f"; per frame ms: {stages}" if stages else ""))
    status = 0
    if getattr(s, "conflicts", None):
        tqdm.write(f"synth: FAILED: {len(s.conflicts)} file(s) written twice with different content beyond the "
                   f"determinism guarantee (README, 'Determinism'; the ledger's conflicts table lists them):",
                   file=sys.stderr)
        for c in s.conflicts:
            tqdm.write(f"  {c}", file=sys.stderr)
        status = 1
    if s.quarantined:
        lost = sum(len(q["frames"]) for q in s.quarantined)
        tqdm.write(f"synth: FAILED: {len(s.quarantined)} task(s) quarantined after repeated failures, {lost} frame(s) "
                   f"not written (the index lists every complete frame; rerun to retry them):", file=sys.stderr)
        for q in s.quarantined:
            fr = q["frames"]
            where = f"sweep variant {q['variant']}: " if q.get("variant") else ""
            tqdm.write(f"  {where}{q['scene']} frames {fr[0]}-{fr[-1]} ({q['attempts']} attempts): {q['error']}",
                       file=sys.stderr)
        return 1
    return status


def cmd_warm(args) -> int:
    """Compile the kernels and build the sensor tables now (scripts/setup.sh runs it)."""
    from render_farm.warm import compile_notice, missing_kernels, warm
    missing = missing_kernels()
    if not missing:
        print("synth: kernels already compiled on this machine; nothing to do")
        return 0
    print(compile_notice(missing, when="") + "; building the sensor tables too", flush=True)
    res = warm()
    from render_farm.warm import note_unused
    note_unused()
    print(f"synth: compiled {len(res['compiled'])} kernels and built the sensor tables in {res['seconds']:.1f} s"
          + (f"; not compiled by the warm-up frame: {', '.join(res['still_missing'])}" if res["still_missing"] else ""))
    return 0


def cmd_status(args) -> int:
    from render_farm.status import read_status, format_status
    from synth.dataset.layout import holds_sweep
    if holds_sweep(Path(args.dir)):              # a sweep: one line per variant
        from render_farm.run_spec import format_sweep_status, sweep_status
        st = sweep_status(Path(args.dir))
        print(json.dumps(st, indent=1) if args.json else format_sweep_status(st))
        return 0
    st = read_status(Path(args.dir))
    print(json.dumps(st, indent=1) if args.json else format_status(st))
    return 0


def cmd_preview(args) -> int:
    from synth.preview import contact_sheet
    from render_farm.preflight import check_spec
    if not 1 <= args.frames <= 100:
        raise SynthError(f"--frames: must lie in 1..100, got {args.frames}")
    out = Path(args.out)
    if out.is_dir():
        raise SynthError(f"--out: {out} is a folder; give the path of a PNG file")
    if not out.parent.is_dir():
        raise SynthError(f"--out: folder {out.parent} does not exist")
    spec = _load(args, seed=args.seed, backend=args.backend, sensor=args.sensor)
    check_spec(spec, Path(args.spec).name)             # as validate and generate do, before rendering
    n = min(args.frames, spec.dataset.scenes * spec.dataset.frames_per_scene)
    contact_sheet(spec, Path(args.spec).name, out, n=n)
    print(f"synth: preview of {n} frame{'s' if n > 1 else ''} -> {args.out}")
    return 0


def cmd_info(args) -> int:
    from synth.dataset.checks import dataset_info
    info = dataset_info(Path(args.dir))
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"{args.dir}: {info['frames']} frames in {info['scenes']} scenes "
          f"(train {info['train']}, test {info['test']}), {info['bytes'] / 1e6:.1f} MB")
    print(f"  image {info['resolution'][0]}x{info['resolution'][1]}, camera {info['camera']}, "
          f"distortion {'none' if not info['distortion'] else str(len(info['distortion'])) + ' coefficients'}")
    print("  objects (id name: frames present):")
    for row in info["objects"]:
        print(f"    {row['id']:3d} {row['name']:20s} {row['frames']}")
    return 0


def cmd_check(args) -> int:
    """Geometry check of a dataset the way a DTTD loader reads it (synthetic or real)."""
    import numpy as np
    from synth.dataset.checks import SPACING_NEIGHBOUR, check_dataset
    res = check_dataset(Path(args.dir), frames=args.frames, min_coverage=args.coverage, max_mm=args.max_mm,
                        min_pixels=args.min_pixels, max_penetration_mm=args.max_penetration_mm,
                        sensor=args.sensor)
    print(f"{args.dir}: {len(res.coverage)} objects in {res.frames_checked} frames: label coverage by projected "
          f"points.xyz min {min(res.coverage):.4f}, median {np.median(res.coverage):.4f}; back-projected depth "
          f"to model surface median {np.median(res.median_mm):.2f} mm, worst object {max(res.median_mm):.2f} mm")
    sp = [v[0] for v in res.splat.values()]
    print(f"  coverage: points splatted by their spacing ({SPACING_NEIGHBOUR}th-neighbour distance "
          f"{min(sp):.1f}-{max(sp):.1f} mm over {len(sp)} models -> radius "
          f"{min(v[1] for v in res.splat.values())}-{max(v[2] for v in res.splat.values())} px at their depth)")
    print(f"  tolerance: {res.tolerance.describe()}: {min(res.tolerance_mm):.2f}-{max(res.tolerance_mm):.2f} mm "
          f"over the checked objects")
    if res.interpenetration_mm:
        print(f"  physics: {len(res.interpenetration_mm)} scenes: models interpenetrate by at most "
              f"{max(res.interpenetration_mm):.2f} mm, sink into the support by at most {max(res.sinking_mm):.2f} mm")
    for line in res.failures[:20]:
        print("  FAIL " + line)
    n_bad = len(res.failures)
    print(f"{args.dir}: " + ("PASS" if res.passed else
                             f"FAIL ({n_bad} failure{'s' if n_bad != 1 else ''}, {len(res.coverage)} objects checked)"))
    return 0 if res.passed else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("validate", help="check a spec without rendering")
    p.add_argument("spec")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("schema", help="print the spec schema as JSON Schema")
    p.add_argument("--out", help="write to this file instead of stdout")
    p.add_argument("--markdown", action="store_true", help="the field reference as a Markdown table")
    p.set_defaults(func=cmd_schema)

    p = sub.add_parser("generate", help="render a spec into a dataset (unified DTTD layout)")
    p.add_argument("spec")
    p.add_argument("--out", required=True, help="output dataset folder (resumes if it holds this spec's output)")
    p.add_argument("--frames", type=int, help="render only the first N frames of the set (in scene order)")
    p.add_argument("--scenes", type=int, help="override dataset.scenes")
    p.add_argument("--seed", type=int, help="override dataset.seed")
    p.add_argument("--workers", type=int, help="worker processes (default: all cores)")
    p.add_argument("--backend", help="raster (default, fast), pyrender, blender")
    p.add_argument("--sensor", help="sensor model name (e.g. ideal, azure_kinect_nfov_unbinned)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--executor", default="local", choices=("local", "ray"),
                   help="local: worker processes here (default); ray: Ray actors (a cluster with --address)")
    p.add_argument("--address", help="Ray cluster to join: auto or HOST:PORT (default: start Ray here)")
    p.add_argument("--batch", type=int, help="frames per task (default: up to one scene)")
    p.add_argument("--recycle-frames", type=int, help="restart a worker after this many frames")
    p.add_argument("--memory-limit-mb", type=float, help="restart a worker above this resident memory")
    p.add_argument("--max-attempts", type=int, help="tries per task before it is quarantined (default 3)")
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("warm", help="compile the kernels and build the sensor tables now (once per machine; "
                                    "otherwise the first generate does it)")
    p.set_defaults(func=cmd_warm)

    p = sub.add_parser("status", help="progress, throughput, ETA, workers and failures of a job (while it runs "
                                      "or after)")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_status)

    p = sub.add_parser("preview", help="contact sheet of a few frames with labels and pose axes")
    p.add_argument("spec")
    p.add_argument("--out", required=True, help="PNG file")
    p.add_argument("--frames", type=int, default=6)
    p.add_argument("--seed", type=int)
    p.add_argument("--backend")
    p.add_argument("--sensor")
    p.set_defaults(func=cmd_preview)

    p = sub.add_parser("check", help="geometry check of a dataset as a DTTD loader reads it (poses, "
                                     "intrinsics, distortion, depth, labels)")
    p.add_argument("dir")
    p.add_argument("--frames", type=int, default=20, help="frames to check, spread over the set")
    p.add_argument("--coverage", type=float, default=0.99, help="min share of label pixels covered by points.xyz")
    p.add_argument("--max-mm", type=float, default=3.0,
                   help="max median back-projection error per object (mm), before the sensor's noise at the "
                        "object's depth is added (see synth/dataset/tolerance.py)")
    p.add_argument("--min-pixels", type=int, default=50, help="skip objects with fewer labelled pixels")
    p.add_argument("--max-penetration-mm", type=float, default=2.0,
                   help="physically placed scenes: max interpenetration of two models, and of a model into its "
                        "support (mm)")
    p.add_argument("--sensor", help="hold depth to this sensor's noise instead of the one the dataset records "
                                    "(kinect_v1, asus_xtion, primesense_carmine, kinect_v2, azure_kinect, ideal)")
    p.set_defaults(func=cmd_check)

    p = sub.add_parser("info", help="counts, objects and sizes of a dataset folder")
    p.add_argument("dir")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_info)
