"""Blender backend, device selection: which Cycles device renders (a GPU when one is present and
wanted, else the CPU with the worker's thread budget)."""

from __future__ import annotations

import os

from synth.errors import SynthError

GPU_BACKENDS = ("OPTIX", "CUDA", "HIP", "ONEAPI", "METAL")


def _cpu_threads() -> int:
    budget = os.environ.get("SYNTH_RENDER_THREADS") or os.environ.get("LP_NUM_THREADS")
    return int(budget) if budget and budget.isdigit() and int(budget) > 0 else (os.cpu_count() or 1)


# Test hook: ``sse42`` makes Cycles run its SSE4.2 CPU kernels on an AVX2 machine, as an older
# CPU would (tests/test_cross_cpu.py measures what that changes: colour and depth within tolerance).
CPU_KERNEL_ENV = "SYNTH_CYCLES_CPU_KERNEL"


def _cpu_label() -> str:
    n = _cpu_threads()
    kernel = ", SSE4.2 kernels" if os.environ.get(CPU_KERNEL_ENV) == "sse42" else ""
    return f"CPU ({n} thread{'s' if n != 1 else ''}{kernel})"


def choose_device(bpy, want: str) -> str:
    """Enable a GPU in Cycles' preferences when wanted/available; returns a description."""
    scene = bpy.context.scene
    scene.cycles.device = "CPU"
    if os.environ.get(CPU_KERNEL_ENV) == "sse42":
        scene.cycles.debug_use_cpu_avx2 = False
        prefs = bpy.context.preferences              # Cycles reads its debug flags only with these on
        prefs.view.show_developer_ui = True
        prefs.experimental.use_cycles_debug = True
    if want == "cpu":
        return _cpu_label()
    try:
        prefs = bpy.context.preferences.addons["cycles"].preferences
    except KeyError:
        prefs = None
    if prefs is not None:
        for backend in GPU_BACKENDS:
            try:
                prefs.compute_device_type = backend
            except TypeError:
                continue
            try:
                prefs.refresh_devices()
            except Exception:
                prefs.get_devices()
            devs = [d for d in prefs.devices if d.type == backend]
            if devs:
                for d in prefs.devices:
                    d.use = d.type == backend
                scene.cycles.device = "GPU"
                return f"GPU {backend}: " + ", ".join(d.name for d in devs)
        prefs.compute_device_type = "NONE"
    if want == "gpu":
        raise SynthError("render.device: 'gpu' asked for but Cycles finds no CUDA/OptiX/HIP/oneAPI/Metal device")
    return _cpu_label()
