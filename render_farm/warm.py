"""Warm caches: the compiled kernels (numba) and the sensor tables a first frame needs.

A new machine compiles the project's numba kernels (``cache=True``: once per machine, kept in
``__pycache__`` or ``$NUMBA_CACHE_DIR``) and builds its sensor tables on its first frame; that
takes minutes on a small CPU, during which a job shows 0 %. :func:`missing_kernels` says which
kernels have no valid cache entry (without compiling anything), ``generate`` prints one line
naming the wait before it starts, and :func:`warm` renders one small frame through the
pipeline in memory so that every kernel the default pipeline uses is compiled and cached
(``synth warm``; ``scripts/setup.sh`` runs it before the demo; a Ray worker runs it before it
reports ready when its node's caches are cold).
"""

from __future__ import annotations

import importlib
import time

#: the modules holding ``@njit(cache=True)`` kernels
KERNEL_MODULES = ("synth.render.raycast", "synth.sensors._fused", "synth.sensors._gather",
                  "synth.sensors._quad_raster", "synth.sensors.tof", "synth.sensors.rgb",
                  "synth.sensors.transform", "synth.sensors.azure_kinect", "synth.sensors.base")
#: seconds to compile one kernel on a quiet 2-core VM (a first generate there took 2-2.5 minutes for
#: these ~20 kernels); while other work runs it is longer: ``synth warm`` of an empty cache took
#: 454 s for 18 kernels (25 s each) at load 8 on 2 cores (2026-12-22). The line generate prints scales it.
SECONDS_PER_KERNEL = 7.0
#: kernels generate's frames do not use (a frame of ``warm`` leaves them uncompiled): not announced
OFF_PATH = {
    "synth.sensors._fused.depth_view": "sensor-report's depth view (synth.calibrate)",
    "synth.sensors._quad_raster.project_depth": "the forward depth -> colour transform (no clean depth)",
    "synth.sensors._quad_raster.raster_blocks": "the forward depth -> colour transform (no clean depth)",
    "synth.sensors._quad_raster.raster_listed": "the forward depth -> colour transform (no clean depth)",
}


def kernels() -> list:
    """Every cached, non-inlined numba dispatcher of the project (inlined ones compile into
    their callers and have no cache entry of their own)."""
    from numba.core.registry import CPUDispatcher
    out = []
    for name in KERNEL_MODULES:
        mod = importlib.import_module(name)
        for v in vars(mod).values():
            if isinstance(v, CPUDispatcher) and v.__module__ == name and v.targetoptions.get("inline") != "always" \
                    and getattr(v, "_cache", None) is not None and type(v._cache).__name__ != "NullCache":
                out.append(v)
    return out


def _cached(dispatcher) -> bool:
    try:
        return bool(dispatcher._cache._cache_file._load_index())      # {} when absent or stale
    except Exception:          # a numba without these internals: assume cached, say nothing
        return True


def missing_kernels(off_path: bool = False) -> list[str]:
    """Names of the kernels with no valid compiled entry on this machine (those of
    :data:`OFF_PATH`, and those a finished run here left uncompiled - :func:`note_unused` -
    only with ``off_path``)."""
    ks = kernels()
    names = [f"{k.__module__}.{k.__name__}" for k in ks if not _cached(k)]
    if off_path:
        return names
    unused = _read_unused().get(_location(ks), [])
    return [n for n in names if n not in OFF_PATH and n not in unused]


def _location(ks) -> str:
    """Where this machine's compiled kernels live (the key of the unused-kernel record)."""
    try:
        return str(ks[0]._cache._cache_path) if ks else ""
    except Exception:
        return ""


def _unused_file():
    from synth.fileio import cache_dir
    return cache_dir() / "kernels_unused.json"


def _read_unused() -> dict:
    import json
    try:
        d = json.loads(_unused_file().read_text())
        return d if isinstance(d, dict) else {}
    except (OSError, ValueError):
        return {}


def note_unused() -> None:
    """After a successful run: the kernels still uncompiled were not on its path; the next run's
    notice leaves them out (a run that does need one compiles it, a few seconds, unannounced)."""
    import json
    from synth.fileio import atomic_write_text
    ks = kernels()
    d = _read_unused()
    d[_location(ks)] = sorted(f"{k.__module__}.{k.__name__}" for k in ks if not _cached(k))
    try:
        _unused_file().parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(_unused_file(), json.dumps(d, indent=1) + "\n")
    except OSError:                  # an unwritable cache only costs a repeated notice
        pass


def compile_notice(missing: list[str], when: str = " before the first frame") -> str | None:
    """The line ``generate`` prints before a cold start, or None when the caches are warm."""
    if not missing:
        return None
    est = len(missing) * SECONDS_PER_KERNEL
    tail = " (later runs start at once; `synth warm` does it ahead)" if when else ""
    return (f"synth: compiling kernels, once per machine ({len(missing)} not cached yet): about {est:.0f} s on a "
            f"quiet machine (longer while other work runs){when}{tail}")


WARM_SPEC = {
    "version": 1,
    "dataset": {"name": "warm", "scenes": 1, "frames_per_scene": 1, "seed": 1},
    "camera": {"preset": "azure_kinect_720p", "resolution": [160, 90]},
    "sensor": "azure_kinect_nfov_unbinned",
    "backend": "raster",
    "objects": [{"assets": "all", "count": [2, 3]}],
    "outputs": {"visibility": True, "amodal_masks": True},
}


def warm(sensors: tuple[str, ...] = ("azure_kinect_nfov_unbinned", "ideal")) -> dict:
    """Render one small frame per sensor in memory (nothing written): compiles and caches the
    kernels and builds the sensor tables. Returns seconds taken and kernels compiled."""
    from synth.pipeline import FrameProducer
    from synth.spec import parse_spec
    t0 = time.perf_counter()
    before = set(missing_kernels())
    for s in sensors:
        spec = parse_spec({**WARM_SPEC, "sensor": s}, "warm.yaml")
        p = FrameProducer(spec, "warm.yaml")
        try:
            p.produce(0, 0)
        finally:
            p.close()
    after = set(missing_kernels())
    return {"seconds": time.perf_counter() - t0, "compiled": sorted(before - after), "still_missing": sorted(after)}
