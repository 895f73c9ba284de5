"""Units, axes and the degenerate-input check of ``synth repair``."""

from __future__ import annotations

import numpy as np

from synth.errors import SynthError
from synth.meshfix.mesh import ScanMesh, face_areas

#: Plausible bounding-box diagonal of a hand-held object, metres.
MIN_DIAG_M, MAX_DIAG_M = 0.01, 1.5
#: Sizes a unit guess may rest on: when two units both give a size in this range (or
#: both give a plausible size and neither gives one in it), the guess is ambiguous.
TYPICAL_DIAG_M = (0.02, 0.8)
UNIT_SCALES = {"m": 1.0, "cm": 0.01, "mm": 0.001}



def choose_units(diag: float, kind: str, units: str, fname: str) -> tuple[float, str]:
    """Scale to metres from the size; an error when no unit gives a plausible size, or
    when the guess would be ambiguous (asks for ``--units``)."""
    def plausible(d: float) -> bool:
        return MIN_DIAG_M <= d <= MAX_DIAG_M

    def typical(d: float) -> bool:
        return TYPICAL_DIAG_M[0] <= d <= TYPICAL_DIAG_M[1]

    if units != "auto":
        scale = UNIT_SCALES[units]
        if not plausible(diag * scale):
            raise SynthError(
                f"{fname}: size: bounding-box diagonal {diag * scale:.4g} m in {units} is implausible "
                f"for a hand-held object (expected {MIN_DIAG_M * 100:g} cm..{MAX_DIAG_M:g} m)")
        return scale, f"{units} (given)"
    if kind == "gltf":
        if not plausible(diag):
            raise SynthError(
                f"{fname}: size: glTF is metric but the bounding-box diagonal is {diag:.4g} m, implausible "
                f"for a hand-held object (expected {MIN_DIAG_M * 100:g} cm..{MAX_DIAG_M:g} m)")
        return 1.0, "m (glTF)"
    candidates = [(u, s) for u, s in UNIT_SCALES.items() if plausible(diag * s)]
    if not candidates:
        raise SynthError(
            f"{fname}: size: bounding-box diagonal {diag:.4g} (file units) is implausible for a "
            f"hand-held object in m, cm or mm (expected {MIN_DIAG_M * 100:g} cm..{MAX_DIAG_M:g} m); "
            "check the file or pass --units")
    if len(candidates) == 1:
        return candidates[0][1], f"{candidates[0][0]} (detected from size)"
    usual = [(u, s) for u, s in candidates if typical(diag * s)]
    if len(usual) == 1:
        return usual[0][1], f"{usual[0][0]} (detected from size)"
    readings = " or ".join(f"{_size(diag * s)} in {u}" for u, s in candidates)
    raise SynthError(
        f"{fname}: units: ambiguous - bounding-box diagonal {diag:.4g} (file units) reads as {readings}; "
        f"pass --units {' or --units '.join(u for u, _ in candidates)}")


def _size(metres: float) -> str:
    return f"{metres:.3g} m" if metres >= 1 else f"{metres * 100:.3g} cm"


def axes_matrix(kind: str) -> np.ndarray:
    """Rotation to Z-up: glTF is Y-up (x, y, z) -> (x, -z, y); OBJ/PLY are taken as Z-up."""
    m = np.eye(4)
    if kind == "gltf":
        m[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]
    return m


def check_degenerate(mesh: ScanMesh, fname: str) -> None:
    """One clear line for inputs that cannot become a solid: every face degenerate, or
    fewer than four faces with area."""
    diag = mesh.diagonal()
    if diag <= 0:
        raise SynthError(f"{fname}: vertices: all vertices coincide (zero size)")
    good = int((face_areas(mesh.vertices, mesh.faces) > (1e-9 * diag) ** 2).sum())
    if good == 0:
        raise SynthError(f"{fname}: faces: all {mesh.n_faces:,} faces are degenerate (zero area, e.g. "
                         "collinear vertices); nothing to repair")
    if good < 4:
        raise SynthError(f"{fname}: faces: only {good} face{'s' if good > 1 else ''} with area; a closed "
                         "object model needs a surface that encloses a volume (at least 4 faces)")
