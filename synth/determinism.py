"""Same output bytes on every x86-64-v3 CPU: the numeric libraries' CPU dispatch pinned to one target.

A dataset is a function of its spec and seed - across workers, executors and the CPUs of a mixed
cluster. Our own compiled kernels (numba) are written for that: no ``fastmath`` anywhere, so LLVM
neither reassociates, nor contracts ``a * b + c`` into an FMA, nor substitutes approximate
functions, and what it vectorises gives the IEEE result of the scalar loop whatever the
instruction set (``tests/test_cross_cpu.py`` compiles them for the host, for generic x86-64 and
for Haswell and requires the same bytes). The libraries underneath choose code paths by CPU at
run time, and some of those paths round differently:

- numpy's AVX-512 loops of ``exp``/``log`` (float64 and float32) and its SVML-based AVX-512 loops
  (``power``, ``arctan2``, ``log10``, ...) differ from its AVX2/FMA3 and scalar loops in the last
  bit (``np.log`` in the black-body colour of a light changed a ``_meta.json``);
- OpenBLAS picks a kernel family per CPU (SkylakeX, Cooperlake, Haswell, Zen): ``@`` on small
  matrices accumulates differently per family;
- OpenCV dispatches filters and remaps to AVX2 or AVX-512 code.

:func:`pin_environment` (called when ``synth`` is imported, before numpy, OpenCV or OpenBLAS
load) pins each to the same target on every machine that has AVX2 and FMA (x86-64-v3: Intel
since Haswell, 2013; AMD since Excavator/Zen): numpy's AVX-512 dispatch off (its AVX2/FMA3
loops run everywhere), OpenBLAS's Haswell kernels, OpenCV's AVX-512 dispatch off, llvmpipe
8-wide. glibc's libm needs nothing: it selects its FMA variants on every such CPU. A variable
the user has set already is kept (and reported by :func:`status`). The pins are environment
variables, so every process synth starts - spawned local workers, Ray actors
(``runtime_env``) - inherits them. A process that imported numpy before synth runs
unpinned: :func:`status` says so, and workers warn.

Only the standard library here: this module must be importable before anything numeric.
"""

from __future__ import annotations

import os
import platform
import sys

PROFILE = "x86-64-v3"

# numpy's names (numpy.core._multiarray_umath.__cpu_features__); ones a CPU lacks are ignored
_NUMPY_AVX512 = "AVX512F AVX512CD AVX512_KNL AVX512_KNM AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL AVX512_SPR"


def _cpu_flags() -> set[str]:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def pinned_env(flags: set[str] | None = None) -> dict[str, str]:
    """The variables that pin this machine's numeric libraries to the profile (empty where the
    CPU is not x86-64-v3: there is nothing to pin it to)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return {}
    flags = _cpu_flags() if flags is None else flags
    if not {"avx2", "fma"} <= flags:
        return {}
    env = {"OPENBLAS_CORETYPE": "Haswell", "LP_NATIVE_VECTOR_WIDTH": "256"}
    if "avx512f" in flags:
        env["NPY_DISABLE_CPU_FEATURES"] = _NUMPY_AVX512
        # OpenCV's wheels dispatch to one AVX-512 target; naming it where it is absent prints a warning
        if {"avx512bw", "avx512vl", "avx512dq", "avx512cd"} <= flags:
            env["OPENCV_CPU_DISABLE"] = "AVX512-SKX"
    return env


_LATE: list[str] = []        # libraries already loaded when pin_environment first ran


def pin_environment() -> None:
    """Set the pins in ``os.environ`` (a variable already set is left as it is). Effective for
    this process only for the libraries not loaded yet, and for every process started after."""
    missing = {k: v for k, v in pinned_env().items() if k not in os.environ}
    loaded = [m for m in ("numpy", "cv2") if m in sys.modules]
    if missing and loaded and not _LATE:       # (a process started with the pins is pinned whatever it loaded first)
        _LATE.extend(loaded)
    os.environ.update(missing)


def status() -> dict:
    """Whether this process's numerics follow the profile: ``{"profile", "pinned", "notes"}``."""
    want = pinned_env()
    notes = []
    if not want:
        notes.append(f"this CPU is not {PROFILE} (AVX2 + FMA): its output bytes may differ from other machines'")
    for k, v in want.items():
        if os.environ.get(k) != v:
            notes.append(f"{k}={os.environ.get(k)!r} in the environment (the profile pins {v!r})")
    if _LATE:
        notes.append(f"{' and '.join(_LATE)} loaded before synth: this process's numerics are the CPU's own")
    return {"profile": PROFILE, "pinned": not notes, "notes": notes}
