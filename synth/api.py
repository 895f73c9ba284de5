"""synth's public API: the functions behind every command, for scripts, notebooks and services.

A discoverable facade over the layers (README, "Layout of the code"): each name below is the
library function a ``synth`` command calls; the CLI only parses arguments and prints what they
return. Everything raises :class:`~synth.errors.SynthError` (one line naming the file and the
field) for bad input.

    from synth import api
    spec = api.load_spec("scene_specs/demo.yaml")
    api.check_spec(spec, "demo")                       # what `synth validate` checks
    run = api.run_spec(spec, "demo", "out/demo")       # `synth generate` (a sweep too)
    api.check_dataset(Path("out/demo"))                 # `synth check`
    api.export_bop("out/demo", "out/demo_bop")          # `synth export bop`
"""

from __future__ import annotations

from render_farm.preflight import check_spec
from render_farm.run import generate
from render_farm.run_spec import run_spec, sweep_status
from synth.calibrate.fit import fit as fit_sensor
from synth.calibrate.report import run_report as sensor_report
from synth.dataset.bop import export_bop
from synth.dataset.checks import check_dataset, dataset_info
from synth.dataset.coco import export_coco
from synth.dataset.compare import compare
from synth.dataset.importers import run_import
from synth.eval.evaluate import evaluate, load_estimates, load_ground_truth
from synth.meshfix.repair import repair
from synth.preview import contact_sheet
from synth.spec import load_spec, parse_spec

__all__ = [
    "load_spec", "parse_spec", "check_spec",                       # specs
    "run_spec", "generate", "sweep_status", "contact_sheet",       # rendering
    "check_dataset", "dataset_info", "compare",                    # datasets
    "export_bop", "export_coco", "run_import",                     # formats
    "load_ground_truth", "load_estimates", "evaluate",             # pose evaluation
    "repair",                                                      # scans
    "sensor_report", "fit_sensor",                                 # sensors against real captures
]
