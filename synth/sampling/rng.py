"""Random streams derived from (spec seed, scene index, frame index).

Any frame can be re-rendered alone, and output never depends on worker count or order: each
frame's generators are pure functions of the seed and its indices. Each stage gets its own
stream, so changing what one stage draws leaves the others' draws unchanged.
"""

from __future__ import annotations

import numpy as np

_SCENE, _FRAME = 1, 2
# A stream's position is part of its seed: new streams go at the end. "appearance" draws a
# scene's lights, background (surfaces, textures, environment) and materials.
STREAMS = ("placement", "camera", "appearance", "sensor", "rgb")


def scene_rng(seed: int, scene: int, stream: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, _SCENE, scene, STREAMS.index(stream)]))


def frame_rng(seed: int, scene: int, frame: int, stream: str) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, _FRAME, scene, frame, STREAMS.index(stream)]))


def uniform(rng: np.random.Generator, rng_range) -> float:
    lo, hi = rng_range
    return float(lo) if lo == hi else float(rng.uniform(lo, hi))


def integer(rng: np.random.Generator, rng_range) -> int:
    lo, hi = rng_range
    return int(lo) if lo == hi else int(rng.integers(lo, hi + 1))
