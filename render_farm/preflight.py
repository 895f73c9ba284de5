"""Before a job starts: everything about a spec that can be checked without rendering (assets,
textures, maps, backend, sensor), and how many workers this machine's memory holds."""

from __future__ import annotations

import os
import sys
from pathlib import Path

from synth.assets import AssetLibrary
from synth.assets.checks import check_model
from synth.assets.registry import BUNDLED
from synth.errors import SynthError
from synth.pipeline import load_library
from synth.render.base import BACKENDS
from synth.sampling.background import check_background_images
from synth.sampling.frame import FrameSampler
from synth.sensors import SENSORS, create_sensor
from synth.spec import Spec



def check_spec(spec: Spec, name: str) -> tuple[AssetLibrary, FrameSampler]:
    """Everything that can be checked without rendering: assets, textures, maps, backend, sensor."""
    library = load_library(spec, name)
    if library.missing:                 # one line; the spec may select the rest
        print(f"synth: note: {library.root}: {len(library.missing)} object(s) of the id table have no mesh file and "
              f"are left out: {', '.join(sorted(library.missing))}", file=sys.stderr)
    sampler = FrameSampler(spec, library, name)
    if spec.backend not in BACKENDS:
        raise SynthError(f"{name}: backend: unknown renderer {spec.backend!r} (choose from {', '.join(BACKENDS)})")
    if spec.sensor.name not in SENSORS:
        raise SynthError(f"{name}: sensor.name: unknown sensor {spec.sensor.name!r} "
                         f"(choose from {', '.join(SENSORS)})")
    try:
        create_sensor(spec.sensor.name, spec.sensor.params)
    except SynthError as exc:
        raise SynthError(f"{name}: {exc}") from None
    check_background_images(spec, sampler, name)
    check_models(sampler, name)
    workers_that_fit(spec, name, sampler.camera)
    return library, sampler


def check_models(sampler: FrameSampler, name: str) -> None:
    """Load every model the spec can place once (textures decoded, geometry checked) - the
    bundled library is checked by its own tests; models from user folders were checked as
    they were added."""
    seen = set()
    for gi, (pool, _) in enumerate(sampler.groups):
        for a in pool:
            if a.mesh_path in seen or Path(a.mesh_path).resolve().is_relative_to(BUNDLED.resolve()):
                continue
            seen.add(a.mesh_path)
            try:
                check_model(a.mesh_path)
            except SynthError as exc:
                raise SynthError(f"{name}: objects[{gi}]: asset '{a.name}': {exc}") from None


# Peak memory of one worker (measured on the raster backend: ~320 MB at 512x512, ~1060 MB at
# 2048x2048 with four objects): a fixed part plus ~190 bytes per colour pixel (render buffers,
# distortion maps, sensor images, encoders), plus the depth camera's fixed-size buffers.
WORKER_BASE_MB = {"ideal": 350.0}
WORKER_BASE_MB_SENSOR = 550.0
WORKER_BYTES_PER_PIXEL = 200.0
MEMORY_ENV = "SYNTH_MEMORY_MB"       # memory synth may plan with (default: the machine's MemAvailable)


def worker_memory_mb(spec: Spec, camera) -> float:
    base = WORKER_BASE_MB.get(spec.sensor.name, WORKER_BASE_MB_SENSOR)
    objects = sum(g.count[1] for g in spec.objects)
    per_px = WORKER_BYTES_PER_PIXEL + (2.0 * objects if (spec.outputs.visibility or spec.outputs.amodal_masks) else 0)
    return base + per_px * camera.width * camera.height / 1e6


def available_memory_mb() -> float | None:
    env = os.environ.get(MEMORY_ENV)
    if env:
        try:
            return float(env)
        except ValueError:
            raise SynthError(f"{MEMORY_ENV}: expected a number of MB, got {env!r}") from None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return None


def workers_that_fit(spec: Spec, name: str, camera, wanted: int | None = None) -> int:
    """How many workers the machine's memory holds at the spec's resolution (at least one, else
    a one-line refusal naming camera.resolution and what fits)."""
    wanted = wanted or os.cpu_count() or 1
    avail = available_memory_mb()
    if avail is None:
        return wanted
    need = worker_memory_mb(spec, camera)
    fit = int(0.9 * avail // need)
    if fit < 1:
        mp = max(0.0, (0.9 * avail - (need - WORKER_BYTES_PER_PIXEL * camera.width * camera.height / 1e6))
                 / WORKER_BYTES_PER_PIXEL)
        raise SynthError(f"{name}: camera.resolution: {camera.width}x{camera.height} needs about {need / 1024:.1f} GB "
                         f"per worker, {avail / 1024:.1f} GB is available (about {mp:.1f} megapixels fit)")
    return min(wanted, fit)
