"""A first run that explains itself: with empty kernel caches ``generate`` says it is compiling
before it waits, and not again once they are warm; "first up" is the first frame written."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading

import pytest

from conftest import REPO, write_spec


def _generate(spec, out, env):
    """Run generate, noting for each stderr line whether a frame was on disk when it came."""
    proc = subprocess.Popen([sys.executable, "-m", "synth.cli", "generate", str(spec), "--out", str(out),
                             "--frames", "2", "--workers", "1", "--quiet"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, **env})
    lines: list[tuple[str, bool]] = []

    def read():
        for line in proc.stderr:
            lines.append((line.rstrip("\n"), any((out / "data").glob("*/data/*_meta.json"))
                          if (out / "data").is_dir() else False))
    t = threading.Thread(target=read, daemon=True)
    t.start()
    stdout = proc.communicate(timeout=900)[0]
    t.join(10)
    return proc.returncode, stdout, lines


@pytest.mark.slow
def test_cold_caches_are_announced_before_the_wait(tmp_path):
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba"), "SYNTH_CACHE_DIR": str(tmp_path / "cache")}
    spec = write_spec(tmp_path / "s.yaml", {"sensor": "azure_kinect_nfov_unbinned",
                                            "dataset": {"scenes": 1, "frames_per_scene": 2}})
    rc, stdout, lines = _generate(spec, tmp_path / "cold", env)
    assert rc == 0, lines
    notes = [(ln, frame_written) for ln, frame_written in lines if "compiling kernels, once per machine" in ln]
    assert len(notes) == 1, lines
    assert not notes[0][1]                                # printed before any frame was written
    assert re.search(r"\((\d+) not cached yet\): about (\d+) s on a quiet machine \(longer while other work runs\) before the first frame", notes[0][0])
    m = re.search(r"in ([\d.]+) s = .* first up after ([\d.]+) s", stdout)
    assert m and 0 < float(m.group(2)) <= float(m.group(1)), stdout   # first frame written within the run
    rc, stdout, lines = _generate(spec, tmp_path / "warm", env)          # the same machine, caches warm now
    assert rc == 0 and not any("compiling kernels" in ln for ln, _ in lines), lines
