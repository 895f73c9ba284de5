"""Shared helpers: run the real CLI in a subprocess, write small specs."""

from __future__ import annotations

import copy
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import synth  # noqa: F401  (first: pins the numeric libraries' CPU dispatch before numpy loads)

REPO = Path(__file__).resolve().parents[1]

# A suite started in the background of a non-interactive shell (`bash .ci/run &`, nohup) inherits
# SIGINT ignored, and so would every synth process it starts: the tests that interrupt one as a
# shell's Ctrl-C does would watch it carry on. Catching SIGINT here, as an interactive run does,
# gives the processes the tests start the default disposition again (a caught signal is reset to
# the default across exec; an ignored one stays ignored).
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

# A small, fast spec: 320x180 with DTTD's real lens distortion, 2 tabletop scenes x 3 frames.
SMALL = {
    "version": 1,
    "dataset": {"name": "t", "scenes": 2, "frames_per_scene": 3, "seed": 11, "test_fraction": 0.5},
    "camera": {"preset": "azure_kinect_720p", "resolution": [320, 180]},
    "sensor": "ideal",
    "backend": "raster",
    "objects": [{"assets": "all", "count": [3, 4]}],
    "placement": {"mode": "tabletop", "spread": 0.2},
    "camera_motion": {"mode": "random_views", "distance": [0.6, 0.9], "elevation_deg": [30, 60]},
    "outputs": {"visibility": True, "amodal_masks": False},
}


def merge(base: dict, over: dict) -> dict:
    out = copy.deepcopy(base)
    for k, v in over.items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = v
    return out


def write_spec(path: Path, over: dict | None = None, base: dict = SMALL) -> Path:
    path.write_text(yaml.safe_dump(merge(base, over or {}), sort_keys=False))
    return path


def synth(*args, check: bool = True, timeout: float = 600, env: dict | None = None) -> subprocess.CompletedProcess:
    """Run the real `synth` console entry point."""
    e = dict(os.environ)
    e.update(env or {})
    proc = subprocess.run([sys.executable, "-m", "synth.cli", *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout, env=e)
    if check and proc.returncode != 0:
        raise AssertionError(f"synth {' '.join(map(str, args))} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    return proc


@pytest.fixture
def small_spec(tmp_path) -> Path:
    return write_spec(tmp_path / "small.yaml")


#: a small undistorted camera and the asymmetric bundled objects (importer fixtures)
PINHOLE = {"preset": "custom", "resolution": [320, 180], "fx": 300.0, "fy": 300.0, "cx": 159.5, "cy": 89.5,
           "distortion": []}
ASYMMETRIC = ["cereal_box", "cheez-it_box", "pop-tarts_box", "mustard"]


@pytest.fixture(scope="module")
def gen(tmp_path_factory):
    """Two clean pinhole frames of asymmetric objects at 0.55-0.7 m (YCB-Video's working range): the
    ground truth the importer tests write their BOP / YCB-V fixtures from (test_import,
    test_real_captures; generated once per module)."""
    d = tmp_path_factory.mktemp("imp")
    spec = write_spec(d / "g.yaml", {"dataset": {"name": "g", "scenes": 1, "frames_per_scene": 2},
                                     "camera": PINHOLE, "objects": [{"assets": ASYMMETRIC, "count": [3, 4]}],
                                     "camera_motion": {"distance": [0.55, 0.7]}})
    synth("generate", spec, "--out", d / "gen", "--quiet", "--workers", "1")
    return d / "gen"
