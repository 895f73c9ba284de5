"""What a dataset's files guarantee when the same frame is made twice: on another worker, executor
or CPU, or again on a retry or resume (README, "Determinism").

Every file of every backend is exact - the same bytes for the same spec and seed on every
x86-64-v3 CPU (:mod:`synth.determinism`) - except two files of a backend whose images come from
a renderer that selects its own CPU code paths: Cycles runs SSE4.2 or AVX2 kernels (and Embree
its own) by instruction set, so its path-traced colour may differ by rounding, and so may its
truth passes by a last bit - which the depth model can turn into a millimetre at a rounding
boundary. For those backends the colour is guaranteed within :data:`COLOUR_TOLERANCE` and the
depth within :data:`DEPTH_TOLERANCE` of any other rendering of the frame; ids, amodal masks and
metadata stay exact (everything after Cycles - sensor model, encoding - is our own code).

A colour image is summarised by a fingerprint (its mean colour in 16 x 9 cells, 432 bytes) so
that two renderings can be compared after one of them is gone (the ledger keeps it); a depth
image's tolerance is checked where both images exist (the digest test), a differing depth hash
of such a backend is accepted by the ledger.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass

import cv2
import numpy as np

from synth.dataset.layout import FRAME_FILES


@dataclass(frozen=True)
class ColourTolerance:
    """Two renderings of a frame's colour agree when the mean absolute difference (8-bit levels,
    all channels) is at most ``mean_abs`` and their PSNR is at least ``psnr_db``; fingerprints
    (cell means) agree when no cell differs by more than ``cell_abs`` levels."""
    mean_abs: float = 1.0
    psnr_db: float = 40.0
    cell_abs: float = 2.0


COLOUR_TOLERANCE = ColourTolerance()


@dataclass(frozen=True)
class DepthTolerance:
    """Two renderings of a frame's depth (uint16 mm) agree when at most ``changed_fraction`` of the
    pixels differ, no pixel that is valid in both differs by more than ``max_mm``, and at most
    ``validity_fraction`` of the pixels are valid in one only."""
    changed_fraction: float = 1e-3
    max_mm: int = 1
    validity_fraction: float = 1e-3


DEPTH_TOLERANCE = DepthTolerance()

# backends whose colour is guaranteed within COLOUR_TOLERANCE only (the rest: exact bytes)
TOLERANT_COLOUR = frozenset({"blender"})

FINGERPRINT_CELLS = (16, 9)


_COLOUR_SUFFIX = FRAME_FILES["color"].format(stem="")
_DEPTH_SUFFIX = FRAME_FILES["depth"].format(stem="")


def tolerant(file_name: str, backend: str) -> bool:
    """Whether this file of this backend's frames is guaranteed within tolerance (not exact)."""
    return backend in TOLERANT_COLOUR and file_name.endswith((_COLOUR_SUFFIX, _DEPTH_SUFFIX))


def is_colour(file_name: str) -> bool:
    return file_name.endswith(_COLOUR_SUFFIX)


def depth_difference(a: np.ndarray, b: np.ndarray, tol: DepthTolerance = DEPTH_TOLERANCE) -> str | None:
    """None when two uint16 depth images agree within ``tol``, else why not (one line)."""
    if a.shape != b.shape:
        return f"sizes differ ({a.shape} vs {b.shape})"
    a, b = a.astype(np.int64), b.astype(np.int64)
    both = (a > 0) & (b > 0)
    changed = float((a != b).mean())
    flips = float(((a > 0) != (b > 0)).mean())
    worst = int(np.abs(a - b)[both].max()) if both.any() else 0
    if changed > tol.changed_fraction or flips > tol.validity_fraction or worst > tol.max_mm:
        return (f"depth differs on {100 * changed:.3f} % of the pixels (validity on {100 * flips:.3f} %), by up "
                f"to {worst} mm (tolerance: {100 * tol.changed_fraction:g} %, {100 * tol.validity_fraction:g} %, "
                f"{tol.max_mm} mm)")
    return None


def colour_difference(a: np.ndarray, b: np.ndarray, tol: ColourTolerance = COLOUR_TOLERANCE) -> str | None:
    """None when two uint8 colour images agree within ``tol``, else why not (one line)."""
    if a.shape != b.shape:
        return f"sizes differ ({a.shape} vs {b.shape})"
    d = np.abs(a.astype(np.float64) - b.astype(np.float64))
    mean, mse = float(d.mean()), float((d * d).mean())
    psnr = float("inf") if mse == 0 else 10 * np.log10(255.0 ** 2 / mse)
    if mean > tol.mean_abs or psnr < tol.psnr_db:
        return (f"colour differs by {mean:.3f} levels on average, PSNR {psnr:.1f} dB "
                f"(tolerance: <= {tol.mean_abs} levels, >= {tol.psnr_db} dB)")
    return None


def fingerprint(rgb: np.ndarray) -> str:
    """The colour image's mean per cell of a 16 x 9 grid, rounded to 8 bits, base64."""
    cells = cv2.resize(rgb, FINGERPRINT_CELLS, interpolation=cv2.INTER_AREA)
    return base64.b64encode(np.ascontiguousarray(cells, np.uint8).tobytes()).decode("ascii")


def fingerprints_differ(a: str, b: str, tol: ColourTolerance = COLOUR_TOLERANCE) -> str | None:
    """None when two fingerprints agree within ``tol.cell_abs``, else why not."""
    x = np.frombuffer(base64.b64decode(a), np.uint8).astype(int)
    y = np.frombuffer(base64.b64decode(b), np.uint8).astype(int)
    if x.shape != y.shape:
        return "colour fingerprints of different sizes"
    worst = int(np.abs(x - y).max()) if x.size else 0
    return None if worst <= tol.cell_abs else f"colour cell means differ by up to {worst} levels (tolerance {tol.cell_abs:g})"


def differences(old: dict[str, str], new: dict[str, str], backend: str, old_colour: str | None = None,
                new_colour: str | None = None) -> list[str]:
    """The files of two writes of one frame (``{name: sha256}``) that differ beyond the guarantee,
    each as 'NAME: why'. A tolerant colour file is compared by fingerprint where both writes have
    one; without them a differing tolerant file is accepted (its guarantee cannot be checked)."""
    out = []
    for name in sorted(old.keys() | new.keys()):
        if name not in old or name not in new:
            out.append(f"{name}: written by only one of the two")
        elif old[name] != new[name]:
            if not tolerant(name, backend):
                out.append(f"{name}: different bytes (exact for backend {backend!r})")
            elif is_colour(name) and old_colour and new_colour:
                why = fingerprints_differ(old_colour, new_colour)
                if why:
                    out.append(f"{name}: {why}")
    return out
