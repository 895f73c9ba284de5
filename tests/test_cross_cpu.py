"""Same bytes on every CPU (README "Determinism", synth/determinism.py, synth/dataset/reproducible.py).

- The digest spec rendered with the numba kernels compiled for generic x86-64 (SSE2, no FMA) and
  for Haswell (AVX2 + FMA; glibc told the CPU has no AVX-512), each with its own empty kernel
  cache, gives the checked-in digest's bytes - the ones this machine's own CPU target gives in
  tests/test_digest.py - for raster and pyrender. Being a new machine's first run (empty kernel
  cache), the raster run also shows that generate announces the compiling before it waits, and
  the pyrender run after it that the warm cache is not announced.
- Cycles' SSE4.2 kernels (an older CPU's) give the same ids, masks and metadata as its AVX2
  kernels, and colour and depth within the stated tolerances.
- The numeric pins are in force in a synth process; the ledger reports a frame written twice with
  different bytes, naming the file, except where the guarantee allows it.
"""

from __future__ import annotations

import base64
import json
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from render_farm.ledger import Ledger
from synth import determinism
from synth.dataset.reproducible import COLOUR_TOLERANCE, colour_difference, fingerprint
from test_digest import DATA, REPO, SPEC, check_against_digest

HOST_FLAGS = determinism._cpu_flags()

# glibc's names of the AVX-512 features (hwcaps tunable): its ifuncs then choose as on a Haswell
NO_AVX512_GLIBC = "glibc.cpu.hwcaps=-AVX512F,-AVX512CD,-AVX512BW,-AVX512DQ,-AVX512VL,-AVX512ER,-AVX512PF"

TARGETS = {
    "generic": {"NUMBA_CPU_NAME": "generic"},
    # NUMBA_CPU_FEATURES empty: the target's own features, not the host's
    "haswell": {"NUMBA_CPU_NAME": "haswell", "NUMBA_CPU_FEATURES": "", "GLIBC_TUNABLES": NO_AVX512_GLIBC},
}


def generate_with(backend: str, out, extra_env: dict) -> tuple[str, list[tuple[str, bool]]]:
    """Run generate on the digest spec; (stdout, [(stderr line, whether a frame was on disk when it came)])."""
    env = dict(os.environ, PYTHONPATH=str(REPO), **extra_env)
    proc = subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", SPEC.name, "--out", str(out),
                             "--backend", backend, "--workers", "1", "--quiet"], cwd=DATA, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    lines: list[tuple[str, bool]] = []
    stdout: list[str] = []

    def read_stderr():
        for line in proc.stderr:
            lines.append((line.rstrip("\n"), any(Path(out).glob("data/*/data/*_meta.json"))))
    # each pipe has one reader (communicate() would race the stderr thread for the lines)
    readers = [threading.Thread(target=read_stderr, daemon=True),
               threading.Thread(target=lambda: stdout.append(proc.stdout.read()), daemon=True)]
    for r in readers:
        r.start()
    try:
        proc.wait(timeout=900)
    finally:
        proc.kill()
    for r in readers:
        r.join(10)
    stdout = "".join(stdout)
    assert proc.returncode == 0, f"generate --backend {backend} with {extra_env} failed:\n" + \
        "\n".join(ln for ln, _ in lines)[-3000:]
    return stdout, lines


def compiling_notes(lines: list[tuple[str, bool]]) -> list[tuple[str, bool]]:
    return [(ln, written) for ln, written in lines if "compiling kernels, once per machine" in ln]


@pytest.mark.slow
@pytest.mark.parametrize("target", sorted(TARGETS))
def test_kernels_compiled_for_other_cpus_give_the_same_bytes(tmp_path, target):
    if target == "haswell" and not {"avx2", "fma"} <= HOST_FLAGS:
        pytest.skip("this CPU cannot run Haswell code")
    env = dict(TARGETS[target], NUMBA_CACHE_DIR=str(tmp_path / "numba_cache"),    # compiled afresh,
               SYNTH_CACHE_DIR=str(tmp_path / "cache"))     # and no record of another run's unused kernels
    for backend in ("raster", "pyrender"):
        stdout, lines = generate_with(backend, tmp_path / backend, env)
        check_against_digest(backend, tmp_path / backend)
        notes = compiling_notes(lines)
        if backend == "raster":
            # a first run on a new machine (empty kernel cache) says what the wait is, before it waits
            # (issue 29: it sat at 0 % for minutes), and "first up" is the first frame written
            assert len(notes) == 1 and not notes[0][1], lines
            assert re.search(r"\((\d+) not cached yet\): about (\d+) s on a quiet machine \(longer while other "
                             r"work runs\) before the first frame", notes[0][0]), notes
            m = re.search(r"in ([\d.]+) s = .* first up after ([\d.]+) s", stdout)
            assert m and 0 < float(m.group(2)) <= float(m.group(1)), stdout
        else:
            assert notes == [], lines                    # the same machine, its caches warm now: no line
    assert any((tmp_path / "numba_cache").rglob("*.nbi")), "the kernels were not compiled into the fresh cache"


@pytest.mark.blender
def test_cycles_older_cpu_kernels_keep_ids_exact_and_images_within_tolerance(tmp_path):
    generate_with("blender", tmp_path / "out", {"SYNTH_CYCLES_CPU_KERNEL": "sse42"})
    check_against_digest("blender", tmp_path / "out")


def test_a_synth_process_runs_pinned_numerics():
    code = ("import synth, ctypes, glob, json, numpy\n"
            "from numpy.core._multiarray_umath import __cpu_features__ as f\n"
            "lib = ctypes.CDLL(glob.glob(numpy.__path__[0] + '.libs/libopenblas*')[0])\n"
            "g = lib.openblas_get_corename64_; g.restype = ctypes.c_char_p\n"
            "from synth import determinism\n"
            "print(json.dumps({'avx512f': f['AVX512F'], 'blas': g().decode(), 'status': determinism.status()}))")
    env = {k: v for k, v in os.environ.items() if k not in determinism.pinned_env()}   # a fresh shell's
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    got = json.loads(proc.stdout)
    if not determinism.pinned_env():
        assert not got["status"]["pinned"] and "not x86-64-v3" in got["status"]["notes"][0]
        return
    assert got["status"] == {"profile": "x86-64-v3", "pinned": True, "notes": []}
    assert got["avx512f"] is False                 # numpy's AVX2/FMA3 loops, as on a CPU without AVX-512
    assert got["blas"] == "Haswell"
    late = subprocess.run([sys.executable, "-c", "import numpy, synth; from synth import determinism; "
                           "print(determinism.status()['pinned'])"], capture_output=True, text=True, env=env,
                          timeout=120)
    assert late.stdout.strip() == "False"           # numpy loaded first: said, not hidden


def test_pins_follow_the_cpu():
    v3 = {"avx", "avx2", "fma"}
    assert determinism.pinned_env(set()) == {}                                   # below x86-64-v3: nothing
    assert "NPY_DISABLE_CPU_FEATURES" not in determinism.pinned_env(v3)           # no AVX-512 to switch off
    assert determinism.pinned_env(v3)["OPENBLAS_CORETYPE"] == "Haswell"
    skx = determinism.pinned_env(v3 | {"avx512f", "avx512bw", "avx512vl", "avx512dq", "avx512cd"})
    assert "AVX512F" in skx["NPY_DISABLE_CPU_FEATURES"].split() and skx["OPENCV_CPU_DISABLE"] == "AVX512-SKX"


def _frame(files, colour=None):
    fr = {"scene": "s_synthetic_00000", "frame": 3, "objects": [1], "files": files}
    if colour is not None:
        fr["colour"] = colour
    return fr


FILES = {"00003_color.jpg": "a" * 64, "00003_depth.png": "b" * 64, "00003_meta.json": "c" * 64}


def test_ledger_reports_a_frame_written_twice_with_other_bytes(tmp_path):
    led = Ledger.open(tmp_path)
    assert led.frames_written(1, 1, "w1", "h1", [_frame(FILES)], backend="raster") == []
    assert led.frames_written(1, 2, "w2", "h2", [_frame(FILES)], backend="raster") == []      # same bytes
    other = dict(FILES, **{"00003_depth.png": "d" * 64})
    got = led.frames_written(1, 3, "w3", "h3", [_frame(other)], backend="raster")
    assert len(got) == 1 and "00003_depth.png" in got[0] and "w2 on h2" in got[0] and "w3 on h3" in got[0]
    recolour = dict(FILES, **{"00003_color.jpg": "e" * 64})           # raster colour is exact too
    assert [c["file"] for c in led.conflicts()] == ["00003_depth.png"]
    assert len(led.frames_written(1, 4, "w4", "h4", [_frame(recolour)], backend="raster")) == 2
    led.close()


def test_ledger_allows_blender_images_within_tolerance_only(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (90, 160, 3), dtype=np.uint8)
    near = np.clip(img.astype(int) + rng.integers(-1, 2, img.shape), 0, 255).astype(np.uint8)
    far = np.clip(img.astype(int) + 12, 0, 255).astype(np.uint8)
    assert colour_difference(img, near) is None and colour_difference(img, far) is not None
    led = Ledger.open(tmp_path)
    led.frames_written(1, 1, "w1", "h1", [_frame(FILES, fingerprint(img))], backend="blender")
    again = dict(FILES, **{"00003_color.jpg": "f" * 64})
    assert led.frames_written(1, 2, "w2", "h2", [_frame(again, fingerprint(near))], backend="blender") == []
    third = dict(FILES, **{"00003_color.jpg": "9" * 64})
    got = led.frames_written(1, 3, "w3", "h3", [_frame(third, fingerprint(far))], backend="blender")
    assert len(got) == 1 and "00003_color.jpg" in got[0]
    worst = int(re.search(r"differ by up to (\d+) levels", got[0]).group(1))
    assert 11 <= worst <= 13                      # 12 levels brighter, against the near copy's +-1
    depth = dict(third, **{"00003_depth.png": "0" * 64})     # Blender depth: within tolerance, not exact
    assert led.frames_written(1, 4, "w4", "h4", [_frame(depth, fingerprint(far))], backend="blender") == []
    meta = dict(depth, **{"00003_meta.json": "1" * 64})                       # its metadata stays exact
    got = led.frames_written(1, 5, "w5", "h5", [_frame(meta, fingerprint(far))], backend="blender")
    assert [g.split(":")[0].split("/")[-1] for g in got] == ["00003_meta.json"]
    assert len(base64.b64decode(fingerprint(img))) == 16 * 9 * 3
    assert COLOUR_TOLERANCE.cell_abs < 12
    led.close()
