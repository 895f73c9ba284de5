"""Dataclasses for what ``synth repair`` measures and writes to ``report.json``."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np


@dataclass
class MeshMetrics:
    """Topology and geometry of one mesh (lengths in metres, output frame)."""

    faces: int
    vertices: int
    components: int
    boundary_edges: int
    holes: int
    non_manifold_edges: int
    non_manifold_vertices: int
    self_intersecting_faces: int
    two_manifold: bool
    watertight: bool
    consistently_oriented: bool
    genus: int | None
    area: float
    volume: float | None
    bbox_min: list[float]
    bbox_max: list[float]
    extents: list[float]
    diagonal: float


@dataclass
class Deviation:
    """Surface-to-surface distances from area-uniform samples (metres)."""

    mean: float
    p95: float
    max: float
    samples: int
    mean_rel_diag: float
    p95_rel_diag: float
    max_rel_diag: float


@dataclass
class TextureError:
    psnr_db: float | None
    rmse: float | None
    samples: int
    note: str = ""


@dataclass
class Step:
    name: str
    seconds: float
    ok: bool = True
    info: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


@dataclass
class RepairReport:
    input_file: str
    output_name: str
    settings: dict[str, Any]
    units: dict[str, Any]
    input_to_output: list[list[float]]
    input: MeshMetrics
    output: MeshMetrics
    deviation_input_to_output: Deviation
    deviation_output_to_input: Deviation
    deviation_reference: str
    #: bbox of that reference (input minus removed support and fragments), output frame
    reference_bbox: dict[str, list[float]]
    texture: TextureError
    new_surface_area: float
    unsupported_surface_area: float
    support_removed: dict[str, Any]
    fragments_removed: dict[str, Any]
    repair_method: str
    acceptance: dict[str, bool]
    steps: list[Step]
    total_seconds: float
    notes: list[str]
    #: the failed acceptance criteria, each with its figures (empty when all pass)
    acceptance_failed: list[str] = field(default_factory=list)
    #: problems worked around (e.g. a missing texture), one line each
    warnings: list[str] = field(default_factory=list)
    #: output -> input distances to the object alone (without the removed support)
    deviation_output_to_object: Deviation | None = None
    #: the flat cap in the support plane: loops capped, new faces and area, loops skipped
    support_cap: dict[str, Any] = field(default_factory=dict)
    #: the open-surface test (vector-area ratio, longest boundary) and its verdict
    open_surface: dict[str, Any] = field(default_factory=dict)
    #: the reconstruction of a fragmented scan: candidates tried and their measured deviation
    reconstruction: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return _jsonable(asdict(self))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        x = float(obj)
        return x if np.isfinite(x) else None
    return obj
