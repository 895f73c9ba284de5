"""``synth sweep-report SWEEP_DIR --real REAL_DIR``: which sweep variant looks most like the real data.

The statistics of :mod:`synth.dataset.compare` (the ones ``synth compare`` reports) are computed
once for the real dataset and once per variant (over up to ``frames`` frames spread over each
set), and every variant is ranked by its distance to the real statistics.

The distance (documented here and in the README; it is what ``report.json`` records):

- per statistic ``s`` with real value ``r`` and variant value ``v`` (scalars):
  ``d_s = |v - r| / max(|r|, floor_s)`` - the relative difference, with a floor for values near
  zero (floors: depth validity 0.05, invalid edge band 0.5 px, plane noise 0.25 mm, luminance
  means 8 grey levels, visible pixels 100 px, object distance 0.05 m);
- the luminance histograms (objects, background) count as the total-variation distance
  ``0.5 * sum |h_v - h_r|`` (0: the same histogram, 1: disjoint);
- a statistic that is missing on either side (no planar patches, no objects) is left out of that
  variant's combined distance and shown as ``-``;
- combined: the mean of the ``d_s`` over the statistics chosen with ``--stats`` (default all).
  Ranks are by combined distance, smallest first (ties keep the sweep's order).

Writes ``OUT/report.json`` (real and per-variant statistics, per-statistic distances, combined
distance, rank), ``OUT/report.png`` (one panel per statistic: its value per variant, the real value
as a line) and returns the table printed by the CLI. ``OUT`` defaults to ``SWEEP_DIR/report``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from synth.fileio import atomic_write_text, ensure_dir, save_figure
from synth.errors import SynthError

# name -> (how to read the scalar from compare's statistics, floor of the relative difference, unit)
SCALARS = {
    "depth_validity": (lambda s: s["depth_validity"]["overall"], 0.05, ""),
    "edge_band_px": (lambda s: s["edge_band"]["width_px"], 0.5, "px"),
    "plane_noise_mm": (lambda s: s["plane_noise"]["median_mm"], 0.25, "mm"),
    "object_luminance": (lambda s: None if s["colour"]["objects_mean"] is None
                         else float(np.mean(s["colour"]["objects_mean"])), 8.0, "grey"),
    "background_luminance": (lambda s: None if s["colour"]["background_mean"] is None
                             else float(np.mean(s["colour"]["background_mean"])), 8.0, "grey"),
    "visible_pixels": (lambda s: s["visibility"]["visible_pixels_median"], 100.0, "px"),
    "object_distance_m": (lambda s: s["poses"]["distance_median_m"], 0.05, "m"),
}
HISTOGRAMS = {
    "luminance_hist_objects": lambda s: s["colour"]["luminance_hist_objects"],
    "luminance_hist_background": lambda s: s["colour"]["luminance_hist_background"],
}
STATS = tuple(SCALARS) + tuple(HISTOGRAMS)


def values(stats: dict) -> dict:
    """The scalar statistics the ranking uses (None where missing)."""
    out = {}
    for k, (get, _, _) in SCALARS.items():
        v = get(stats)
        out[k] = None if v is None else float(v)
    return out


def distances(real: dict, synth: dict) -> dict:
    """Per-statistic distance between two ``dataset_stats`` results (None where missing)."""
    rv, sv = values(real), values(synth)
    d = {}
    for k, (_, floor, _) in SCALARS.items():
        r, v = rv[k], sv[k]
        d[k] = None if r is None or v is None else abs(v - r) / max(abs(r), floor)
    for k, get in HISTOGRAMS.items():
        a, b = np.asarray(get(real), float), np.asarray(get(synth), float)
        d[k] = None if a.sum() == 0 or b.sum() == 0 else float(0.5 * np.abs(a - b).sum())
    return d


def combined(d: dict, stats: tuple[str, ...]) -> float | None:
    got = [d[s] for s in stats if d.get(s) is not None]
    return float(np.mean(got)) if got else None


def sweep_report(sweep_dir: Path, real: Path, out: Path | None = None, frames: int = 50,
                 stats: tuple[str, ...] | None = None) -> dict:
    from synth.dataset.compare import dataset_stats
    from synth.dataset.layout import holds_sweep, read_sweep_index
    sweep_dir, real = Path(sweep_dir), Path(real)
    if frames < 1:
        raise SynthError("--frames: must be >= 1")
    if not sweep_dir.is_dir() or not holds_sweep(sweep_dir):
        raise SynthError(f"{sweep_dir}: not a sweep folder (no sweep.json); give the --out of a sweep's `synth generate`")
    if not real.is_dir():
        raise SynthError(f"--real: {real}: no such folder")
    stats = tuple(stats or STATS)
    bad = [s for s in stats if s not in STATS]
    if bad:
        raise SynthError(f"--stats: unknown statistic {bad[0]!r} (one of: {', '.join(STATS)})")
    index = read_sweep_index(sweep_dir)["variants"]
    for v in index:
        if not (sweep_dir / v["folder"]).is_dir():
            raise SynthError(f"{sweep_dir / v['folder']}: variant {v['variant']} is not rendered yet; "
                             f"rerun `synth generate` on the sweep first")
    out = Path(out) if out else sweep_dir / "report"
    rs = dataset_stats(real, frames)
    rows = []
    for v in index:
        st = dataset_stats(sweep_dir / v["folder"], frames)
        d = distances(rs, st)
        rows.append({"variant": v["variant"], "values": v["values"], "folder": v["folder"],
                     "statistics": values(st), "distance": d, "combined": combined(d, stats),
                     "frames": st["frames"]})
    order = sorted(range(len(rows)), key=lambda i: (rows[i]["combined"] is None, rows[i]["combined"] or 0.0, i))
    for rank, i in enumerate(order, 1):
        rows[i]["rank"] = rank
    report = {"sweep": str(sweep_dir), "real": str(real), "frames": frames, "stats": list(stats),
              "distance": "per statistic |v - r| / max(|r|, floor) (histograms: total variation); "
                          "combined: mean over the chosen statistics (see synth/sweep_report.py)",
              "floors": {k: f for k, (_, f, _) in SCALARS.items()},
              "real_statistics": values(rs), "ranking": [rows[i]["variant"] for i in order], "variants": rows}
    ensure_dir(out)
    _plot(report, out / "report.png")
    atomic_write_text(out / "report.json", json.dumps(report, indent=1) + "\n")
    return report


def table(report: dict) -> str:
    """The ranking as a text table: rank, variant, combined and per-statistic distances."""
    stats = report["stats"]
    short = {s: s.replace("luminance_hist_", "lumhist_").replace("_luminance", "_lum")[:14] for s in stats}
    head = f"{'rank':>4}  {'variant':40s} {'combined':>8} " + " ".join(f"{short[s]:>14}" for s in stats)
    lines = [head]
    by = {r["variant"]: r for r in report["variants"]}
    for name in report["ranking"]:
        r = by[name]
        f = lambda x: "-" if x is None else f"{x:.3f}"     # noqa: E731
        lines.append(f"{r['rank']:>4}  {name[:40]:40s} {f(r['combined']):>8} "
                     + " ".join(f"{f(r['distance'][s]):>14}" for s in stats))
    real = report["real_statistics"]
    lines.append("real: " + ", ".join(f"{k} {'-' if v is None else f'{v:.3g}'}" for k, v in real.items()))
    return "\n".join(lines)


def _plot(report: dict, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    names = list(SCALARS) + ["combined"]
    rows = report["variants"]
    x = np.arange(len(rows))
    cols = 4
    fig, axes = plt.subplots(2, cols, figsize=(4.2 * cols, 7.5))
    for ax, name in zip(axes.ravel(), names):
        if name == "combined":
            y = [np.nan if r["combined"] is None else r["combined"] for r in rows]
            ax.bar(x, y, color="tab:orange")
            ax.set_title("combined distance (smaller: closer to real)")
        else:
            y = [np.nan if r["statistics"][name] is None else r["statistics"][name] for r in rows]
            ax.plot(x, y, "o", color="tab:orange", label="variants")
            rv = report["real_statistics"][name]
            if rv is not None:
                ax.axhline(rv, color="tab:blue", label="real")
            unit = SCALARS[name][2]
            ax.set_title(name + (f" ({unit})" if unit else ""))
            ax.legend(fontsize=7)
        ax.set_xticks(x)
        ax.set_xticklabels([r["variant"][:3] for r in rows], fontsize=7)
        ax.set_xlabel("variant")
    best = report["ranking"][0] if report["ranking"] else "-"
    fig.suptitle(f"sweep vs real: best {best}", fontsize=10)
    fig.tight_layout()
    save_figure(fig, path, dpi=70)


def cmd_sweep_report(args) -> int:
    stats = tuple(s.strip() for s in args.stats.split(",") if s.strip()) if args.stats else None
    report = sweep_report(Path(args.sweep_dir), Path(args.real), out=Path(args.out) if args.out else None,
                          frames=args.frames, stats=stats)
    print(table(report))
    out = Path(args.out) if args.out else Path(args.sweep_dir) / "report"
    print(f"synth: {len(report['variants'])} variants ranked against {args.real}; closest {report['ranking'][0]}; "
          f"-> {out / 'report.json'}, {out / 'report.png'}")
    return 0


def register(sub) -> None:
    p = sub.add_parser("sweep-report", help="rank a sweep's variants by how close their statistics are to a real "
                                            "dataset's (synth compare's statistics)")
    p.add_argument("sweep_dir", help="the --out of a sweep's synth generate (holds sweep.json)")
    p.add_argument("--real", required=True, help="a real dataset in the layout (e.g. from synth import)")
    p.add_argument("--out", help="report folder (default SWEEP_DIR/report)")
    p.add_argument("--frames", type=int, default=50, help="frames per dataset, spread over the set")
    p.add_argument("--stats", help=f"comma-separated statistics for the combined distance (default all: "
                                   f"{', '.join(STATS)})")
    p.set_defaults(func=cmd_sweep_report)
