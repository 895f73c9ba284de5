"""`synth export bop` and `synth export coco`: a layout dataset in BOP's and COCO's formats."""

from __future__ import annotations

import argparse
from pathlib import Path

from synth.dataset.bop import BOP_JPEG_QUALITY


def cmd_export_bop(args) -> int:
    from synth.dataset.bop import export_bop
    s = export_bop(Path(args.dir), Path(args.out), split=args.split, chunk=args.chunk,
                   keep_distortion=args.keep_distortion, frames=args.frames, backend=args.backend,
                   jpeg_quality=args.jpeg_quality, workers=args.workers, progress=not args.quiet)
    print(f"synth: exported {s.images} images ({s.instances} object instances, {s.objects} models) in "
          f"{s.scenes} scene folders to {s.out} in {s.seconds:.1f} s, {s.bytes / 1e6:.1f} MB; "
          f"{'undistorted' if s.undistorted else 'distortion kept'}; amodal masks rendered for "
          f"{s.rendered_amodal} frames")
    return 0


def cmd_export_coco(args) -> int:
    from synth.dataset.coco import export_coco
    s = export_coco(Path(args.dir), Path(args.out), amodal=args.amodal, frames=args.frames, backend=args.backend,
                    progress=not args.quiet)
    print(f"synth: wrote {s.annotations} annotations of {s.images} images to {s.out} in {s.seconds:.1f} s")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("export", help="export a dataset in the unified layout to BOP or COCO")
    fmt = p.add_subparsers(dest="format", metavar="FORMAT")
    fmt.required = True

    b = fmt.add_parser("bop", help="BOP dataset (models, scene_gt, masks, scene_gt_coco)")
    b.add_argument("dir", help="dataset in the unified layout")
    b.add_argument("--out", required=True, help="new BOP dataset folder")
    b.add_argument("--split", default="train_pbr", help="split folder name (default train_pbr)")
    b.add_argument("--chunk", type=int, default=1000, help="images per BOP scene folder (default 1000)")
    b.add_argument("--keep-distortion", action="store_true",
                   help="copy distorted images as they are and write the coefficients (cam_dist_coeffs)")
    b.add_argument("--frames", type=int, help="export only the first N frames (layout order)")
    b.add_argument("--backend", default="raster", help="renderer for amodal masks the dataset lacks")
    b.add_argument("--jpeg-quality", type=int, default=BOP_JPEG_QUALITY,
                   help=f"quality of re-encoded (undistorted) colour (default {BOP_JPEG_QUALITY})")
    b.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    b.add_argument("--quiet", action="store_true", help="no progress bar")
    b.set_defaults(func=cmd_export_bop)

    c = fmt.add_parser("coco", help="COCO instances JSON (RLE of the visible masks, pycocotools)")
    c.add_argument("dir", help="dataset in the unified layout")
    c.add_argument("--out", required=True, help="COCO JSON file to write")
    c.add_argument("--amodal", action="store_true", help="also the amodal masks (segmentation_amodal)")
    c.add_argument("--frames", type=int, help="only the first N frames (layout order)")
    c.add_argument("--backend", default="raster", help="renderer for amodal masks the dataset lacks")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_export_coco)
