"""`synth eval PREDICTIONS --gt DIR [--out REPORT]`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from synth.errors import SynthError


def cmd_eval(args) -> int:
    from synth.fileio import atomic_write_text, ensure_dir
    from synth.eval.evaluate import evaluate, load_estimates, load_ground_truth, plot, table
    if args.points < 0:
        raise SynthError("--points: must be >= 0 (0 = every point of points.xyz)")
    if args.chunk < 1:
        raise SynthError("--chunk: must be >= 1")
    gt = load_ground_truth(Path(args.gt), n_points=args.points, chunk=args.chunk, split=args.split,
                           frames=args.frames)
    if not len(gt.keys):
        raise SynthError(f"{args.gt}: no ground-truth instances to evaluate")
    if args.symmetric is not None:          # the user's list replaces the model info's marks
        try:
            ids = {int(x) for x in args.symmetric.split(",") if x.strip() and x.strip() != "none"}
        except ValueError:
            raise SynthError(f"--symmetric: expected comma-separated object ids or 'none', got {args.symmetric!r}") \
                from None
        for oid, m in gt.models.items():
            m.symmetric = oid in ids
    est = load_estimates(Path(args.predictions))
    rep = evaluate(gt, est, {"predictions": str(args.predictions), "gt": str(args.gt), "points": args.points,
                             "chunk": args.chunk, "frames": args.frames,
                             "symmetric": sorted(o for o, m in gt.models.items() if m.symmetric)})
    print(table(rep))
    c = rep.counts
    print(f"synth: evaluated {c['gt_instances']} ground-truth instances ({c['matched']} estimated, {c['missing']} "
          f"missing = failures; {c['unmatched_estimates']} estimates match no ground truth) in {rep.seconds:.2f} s")
    if args.out:
        out = Path(args.out)
        ensure_dir(out)
        atomic_write_text(out / "report.json", json.dumps(rep.to_json(), indent=1) + "\n")
        plot(rep, out / "curves.png")
        print(f"synth: report in {out / 'report.json'}, curves in {out / 'curves.png'}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("eval", help="score pose estimates (BOP CSV or JSON): ADD, ADD-S, ADD(S) AUC, "
                                    "< 2 cm, BOP 0.1d recall")
    p.add_argument("predictions", help="BOP CSV (scene_id,im_id,obj_id,score,R,t,time; t in mm) or JSON list")
    p.add_argument("--gt", required=True, help="dataset in the unified layout, or a BOP dataset")
    p.add_argument("--out", help="folder for report.json and curves.png")
    p.add_argument("--points", type=int, default=500,
                   help="model points per object, subsampled from points.xyz (default 500 as DTTD; 0 = all)")
    p.add_argument("--chunk", type=int, default=1000,
                   help="images per BOP scene when numbering a layout dataset (as export bop --chunk)")
    p.add_argument("--split", help="BOP ground truth: the split folder (when it has several)")
    p.add_argument("--frames", choices=("all", "train", "test"), default="all",
                   help="layout ground truth: every frame, or the train/test list's frames")
    p.add_argument("--symmetric", help="object ids scored with ADD-S in ADD(S), comma-separated, or 'none' "
                                       "(default: those whose model info declares a symmetry)")
    p.set_defaults(func=cmd_eval)
