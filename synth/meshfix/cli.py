"""Sub-commands ``synth repair`` and ``synth add-object``.

Nothing here imports PyMeshLab: it only runs in a child process.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from synth.errors import SynthError


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "repair", help="repair a phone scan into a closed, textured object model",
        description="Repair a scanned mesh (OBJ+MTL, GLB/glTF, PLY): weld, fix units/axes, remove the "
                    "support surface and fragments, clean, decimate, close holes, re-texture, recentre.")
    p.add_argument("input", type=Path, help="scan file: .obj (+.mtl, textures), .glb/.gltf or .ply")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--name", help="object name (default: from the input file name)")
    p.add_argument("--target-faces", type=int, default=25_000, help="face count of the result")
    p.add_argument("--texture-size", type=int, default=2048, help="side of the baked texture, pixels")
    p.add_argument("--points", type=int, default=50_000, help="surface samples written to points.xyz")
    p.add_argument("--keep-support", action="store_true", help="do not remove a table/floor plane")
    p.add_argument("--units", choices=("auto", "m", "cm", "mm"), default="auto",
                   help="units of an OBJ/PLY (default: detect from the size)")
    p.add_argument("--max-faces", type=int, default=2_000_000, help="refuse larger inputs")
    p.add_argument("--seed", type=int, default=0, help="seed for surface sampling")
    p.add_argument("--close-method", choices=("auto", "wrap"), default="auto",
                   help="auto: fill holes, alpha wrap where that fails; wrap: always alpha wrap")
    p.add_argument("--register", type=Path, metavar="LIBRARY", help="also add the result to this library")
    p.set_defaults(func=run_repair)

    a = subparsers.add_parser("add-object", help="add a repaired object to an asset library",
                              description="Copy a 'synth repair' output folder into an asset library.")
    a.add_argument("dir", type=Path, help="output folder of 'synth repair'")
    a.add_argument("--library", type=Path, required=True, help="library folder (classes.txt, objects/)")
    a.add_argument("--name", help="name in the library (default: the object's name)")
    a.set_defaults(func=run_add_object)


def run_repair(args: argparse.Namespace) -> int:
    from synth.meshfix.pipeline import RepairOptions, repair

    opts = RepairOptions(target_faces=args.target_faces, texture_size=args.texture_size,
                         points=args.points, keep_support=args.keep_support, units=args.units,
                         max_faces=args.max_faces, seed=args.seed, close_method=args.close_method)
    if args.register is not None:
        from synth.meshfix.library import read_classes

        name = args.name or args.input.stem
        if name in read_classes(args.register):
            raise SynthError(f"{args.register / 'classes.txt'}: name: '{name}' is already in the library")
    result = repair(args.input, args.out, args.name, opts)
    rep = result.report
    summary = {
        "out": str(result.out_dir), "faces": rep.output.faces, "watertight": rep.output.watertight,
        "mean_deviation_mm": round(rep.deviation_input_to_output.mean * 1000, 3),
        "texture_psnr_db": None if rep.texture.psnr_db is None else round(rep.texture.psnr_db, 2),
        "seconds": rep.total_seconds, "method": rep.repair_method,
    }
    print(json.dumps(summary))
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
