"""`synth sensor-report`: characterise a depth sensor model on calibration targets."""

from __future__ import annotations

import json

from synth.errors import SynthError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "sensor-report", help="noise, bias, validity and edge behaviour of a sensor model on calibration targets",
        description="Render planes (0.5-4.5 m, reflectivity 0.15/0.5/0.95, incidence 30/60/75 deg) and plate-before-"
                    "wall edges through the raster backend and the sensor model; write DIR/report.json and plots.")
    p.add_argument("--sensor", required=True, help="sensor model name (see synth.sensors.SENSORS)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--width", type=int, default=1280, help="colour image width (height follows 16:9; default 1280)")
    p.add_argument("--reps", type=int, default=50, help="noise repetitions per target (default 50)")
    p.add_argument("--params", default=None, metavar="JSON", help='sensor parameter overrides, e.g. \'{"sigma_1m_mm": 2}\'')
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-plots", action="store_true", help="write report.json only")
    p.set_defaults(func=_run)


def _run(args) -> int:
    from synth.calibrate.report import run_report
    try:
        params = json.loads(args.params) if args.params else {}
    except json.JSONDecodeError as exc:
        raise SynthError(f"--params: not valid JSON ({exc})") from None
    if not isinstance(params, dict):
        raise SynthError("--params: expected a JSON object")
    if args.width < 64:
        raise SynthError("--width: must be at least 64")
    rep = run_report(args.sensor, args.out, width=args.width, reps=args.reps, params=params,
                     plots=not args.no_plots, seed=args.seed)
    print(f"wrote {args.out}/report.json ({len(rep['planes'])} planes, {len(rep['edges'])} edges, {rep['seconds']} s)")
    return 0
