"""synth: synthetic RGB-D scene generation for 6-DoF object pose estimation and tracking."""

__version__ = "0.1.0"
