"""Sub-commands ``synth repair`` and ``synth add-object``.

Nothing here imports PyMeshLab: it only runs in a child process.

Exit status of ``synth repair``: 0 when every acceptance criterion is met; 3
(:data:`synth.meshfix.repair.EXIT_BELOW_ACCEPTANCE`) when the outputs and the report
were written but a criterion failed (one line names them with their figures; 0 with
``--allow-below-acceptance``); 2 for a user error (one line, nothing written).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from synth.errors import SynthError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "repair", help="repair a phone scan into a closed, textured object model",
        description="Repair a scanned mesh (OBJ+MTL, GLB/glTF, PLY): weld, fix units/axes, remove the "
                    "support surface and fragments, clean, decimate, cap the underside, close holes, "
                    "re-texture, recentre. Exit status: 0 all acceptance criteria met; 3 outputs written "
                    "but below acceptance (see --allow-below-acceptance); 2 bad input, nothing written.")
    p.add_argument("input", type=Path, help="scan file: .obj (+.mtl, textures), .glb/.gltf or .ply")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--name", help="object name (default: from the input file name)")
    p.add_argument("--target-faces", type=int, default=25_000, help="face count of the result")
    p.add_argument("--texture-size", type=int, default=2048, help="side of the baked texture, pixels")
    p.add_argument("--points", type=int, default=50_000, help="surface samples written to points.xyz")
    p.add_argument("--keep-support", action="store_true", help="do not remove a table/floor plane")
    p.add_argument("--units", choices=("auto", "m", "cm", "mm"), default="auto",
                   help="units of an OBJ/PLY (default: detect from the size; ambiguous sizes are refused)")
    p.add_argument("--max-faces", type=int, default=2_000_000, help="refuse larger inputs")
    p.add_argument("--seed", type=int, default=0, help="seed for surface sampling")
    p.add_argument("--close-method", choices=("auto", "wrap"), default="auto",
                   help="auto: cap the support hole and fill holes, alpha wrap where that fails; "
                        "wrap: always alpha wrap")
    p.add_argument("--open-scan", choices=("refuse", "shell"), default="refuse",
                   help="an open surface (e.g. a single-view range scan): refuse (default), or close it "
                        "into a thin shell around the scanned surface")
    p.add_argument("--require-texture", action="store_true",
                   help="refuse a scan whose texture is missing or unreadable (default: repair untextured, warn)")
    p.add_argument("--allow-below-acceptance", action="store_true",
                   help="exit 0 even when an acceptance criterion fails (the failure is still printed)")
    p.add_argument("--progress", action="store_true",
                   help="print a line per stage on stderr (default when stderr is a terminal)")
    p.add_argument("--register", type=Path, metavar="LIBRARY", help="also add the result to this library")
    p.set_defaults(func=run_repair)

    a = subparsers.add_parser("add-object", help="add a repaired object to an asset library",
                              description="Copy a 'synth repair' output folder into an asset library.")
    a.add_argument("dir", type=Path, help="output folder of 'synth repair'")
    a.add_argument("--library", type=Path, required=True, help="library folder (classes.txt, objects/)")
    a.add_argument("--name", help="name in the library (default: the object's name)")
    a.set_defaults(func=run_add_object)


def _progress_printer():
    t0 = time.perf_counter()

    def show(text: str) -> None:
        print(f"synth repair: [{time.perf_counter() - t0:6.1f} s] {text}", file=sys.stderr, flush=True)

    return show


def run_repair(args: argparse.Namespace) -> int:
    from synth.meshfix.repair import EXIT_BELOW_ACCEPTANCE, RepairOptions, repair

    show = args.progress or sys.stderr.isatty()
    opts = RepairOptions(target_faces=args.target_faces, texture_size=args.texture_size,
                         points=args.points, keep_support=args.keep_support, units=args.units,
                         max_faces=args.max_faces, seed=args.seed, close_method=args.close_method,
                         open_scan=args.open_scan, require_texture=args.require_texture,
                         progress=_progress_printer() if show else None)
    if args.register is not None:
        from synth.meshfix.library import read_classes

        name = args.name or args.input.stem
        if name in read_classes(args.register):
            raise SynthError(f"{args.register / 'classes.txt'}: name: '{name}' is already in the library")
    result = repair(args.input, args.out, args.name, opts)
    rep = result.report
    for warning in rep.warnings:
        print(f"synth: warning: {warning}", file=sys.stderr)
    o = rep.output
    summary = {
        "out": str(result.out_dir), "faces": o.faces,
        # closed means closed and clean: no self-intersections, two-manifold, one piece
        "watertight": bool(o.watertight and o.self_intersecting_faces == 0 and o.components == 1),
        "self_intersecting_faces": o.self_intersecting_faces,
        "mean_deviation_mm": round(rep.deviation_input_to_output.mean * 1000, 3),
        "mean_deviation_pct_diag": round(rep.deviation_input_to_output.mean_rel_diag * 100, 4),
        "p95_output_to_input_pct_diag": round(rep.deviation_output_to_input.p95_rel_diag * 100, 4),
        "texture_psnr_db": None if rep.texture.psnr_db is None else round(rep.texture.psnr_db, 2),
        "seconds": rep.total_seconds, "method": rep.repair_method,
        "acceptance": "passed" if result.passed else "failed",
    }
    print(json.dumps(summary))
    if not result.passed:
        print(f"synth: below acceptance: {'; '.join(rep.acceptance_failed)} (outputs and report.json "
              f"written to {result.out_dir}"
              + (")" if args.allow_below_acceptance else f"; exit {EXIT_BELOW_ACCEPTANCE}, "
                 "--allow-below-acceptance to accept)"), file=sys.stderr)
        if not args.allow_below_acceptance:
            return EXIT_BELOW_ACCEPTANCE
    if args.register is not None:
        from synth.meshfix.library import add_object

        obj_id, name = add_object(result.out_dir, args.register, result.name)
        print(f"registered '{name}' as id {obj_id} in {args.register}")
    return 0


def run_add_object(args: argparse.Namespace) -> int:
    from synth.meshfix.library import add_object

    obj_id, name = add_object(args.dir, args.library, args.name)
    print(f"registered '{name}' as id {obj_id} in {args.library}")
    return 0
