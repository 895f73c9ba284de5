"""synth: synthetic RGB-D scene generation for 6-DoF object pose estimation and tracking."""

from synth import determinism as _determinism

# before numpy, OpenCV and OpenBLAS load: one numeric code path on every x86-64-v3 CPU
# (synth/determinism.py); inherited by every worker process synth starts
_determinism.pin_environment()

__version__ = "0.1.0"
