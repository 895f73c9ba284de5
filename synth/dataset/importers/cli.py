"""Sub-commands for datasets in the layout that did not come from a spec: `synth import`, `synth compare`."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from synth.errors import SynthError


def cmd_import(args) -> int:
    from synth.dataset.importers import ImportOptions, format_table, run_import
    if args.visib_delta <= 0:
        raise SynthError("--visib-delta: must be > 0 (mm)")
    opts = ImportOptions(visib_delta_mm=args.visib_delta, refine=args.refine, backend=args.backend,
                         icp_max_translation_m=args.icp_max_mm / 1000.0, icp_max_rotation_deg=args.icp_max_deg,
                         test_fraction=args.test_fraction)
    bar = _Bar(not args.quiet)
    opts.warn = bar.warn
    try:
        res = run_import(args.format, Path(args.source), Path(args.out), Path(args.models) if args.models else None,
                         args.frames, opts, progress=bar, split=args.split, sensor=args.sensor)
    finally:
        bar.close()
    line = f"synth: imported {res['frames']} frames ({args.format}) into {args.out}"
    line += (f"; sensor {res['sensor']} ({res['sensor_from']})" if res["sensor"] else
             "; sensor unknown (synth check uses its base tolerance; name it with --sensor)")
    if res["warnings"]:
        line += f"; {len(res['warnings'])} warning(s)"
    if "time_offset" in res:
        line += f"; time offset {res['time_offset'] * 1000:.2f} ms ({res['time_offset_from']})"
    print(line)
    print(format_table(res["objects"], res["flagged"]))
    if args.report:
        Path(args.report).write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


class _Bar:
    """A progress bar on stderr over the frames of an import (tqdm), started once the count is known."""

    def __init__(self, enabled: bool):
        self.enabled, self._bar = enabled, None

    def start(self, total: int) -> None:
        if self.enabled:
            import sys
            from tqdm import tqdm
            self._bar = tqdm(total=total, unit="frame", dynamic_ncols=True, file=sys.stderr)

    def warn(self, line: str) -> None:
        import sys
        from tqdm import tqdm
        tqdm.write(f"synth: warning: {line}", file=sys.stderr)

    def __call__(self, _quality) -> None:
        if self._bar is not None:
            self._bar.update(1)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def cmd_compare(args) -> int:
    from synth.dataset.compare import compare
    rep = compare(Path(args.real), Path(args.synth), Path(args.out), frames=args.frames)
    print(f"synth: compared {rep['real']['frames']} real and {rep['synthetic']['frames']} synthetic frames -> "
          f"{args.out}/report.json, {args.out}/compare.png")
    for line in rep["summary"]:
        print("  " + line)
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("import", help="real annotated captures (bop, ycbv, capture) into the unified layout")
    p.add_argument("format", choices=["bop", "ycbv", "capture"])
    p.add_argument("source", help="BOP dataset root, split or scene folder, YCB-Video video/data folder, or capture folder")
    p.add_argument("--out", required=True, help="output dataset folder (resumes if it holds this import)")
    p.add_argument("--models", help="models folder (default: found beside the source)")
    p.add_argument("--split", help="bop: the split of a BOP dataset root (default: the only one present)")
    p.add_argument("--sensor", help="the capture's depth sensor (kinect_v1, asus_xtion, primesense_carmine, "
                                    "kinect_v2, azure_kinect): synth check's tolerance (default: the source's "
                                    "known sensor)")
    p.add_argument("--frames", help="N (first N), A:B or A:B:STEP of the source's frames")
    p.add_argument("--refine", choices=["icp"], help="refine poses against the measured depth (Open3D ICP)")
    p.add_argument("--visib-delta", type=float, default=15.0,
                   help="mm: a measured surface this far in front of the model occludes it (BOP's rule)")
    p.add_argument("--icp-max-mm", type=float, default=20.0, help="larger ICP corrections are not applied")
    p.add_argument("--icp-max-deg", type=float, default=5.0, help="larger ICP corrections are not applied")
    p.add_argument("--backend", default="raster", help="renderer for labels and model depth")
    p.add_argument("--test-fraction", type=float, default=0.0, help="share of scenes in the test list")
    p.add_argument("--report", help="also write the closing table as JSON here")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_import)

    p = sub.add_parser("compare", help="sim-vs-real report: the same statistics on two datasets in the layout")
    p.add_argument("real")
    p.add_argument("synth")
    p.add_argument("--out", required=True, help="report folder (report.json, compare.png)")
    p.add_argument("--frames", type=int, default=50, help="frames per dataset, spread over the set")
    p.set_defaults(func=cmd_compare)
