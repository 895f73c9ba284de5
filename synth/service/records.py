"""What a job's folder records: ``job.json`` (JobRecord) and the entries of ``frames.log``, and
the reader that refuses a record it cannot trust (the store then lists the job as broken)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from synth.confinement import read_text
from synth.dataset.layout import frame_file
from synth.errors import SynthError

STATES = ("queued", "running", "done", "failed", "cancelled", "broken")
TERMINAL = ("done", "failed", "cancelled", "broken")     # broken: a job record or frame log the server cannot read


class QueueFull(Exception):
    pass


@dataclass
class JobRecord:
    """What ``job.json`` holds."""

    id: str
    spec_name: str
    state: str = "queued"
    created: float = 0.0
    started: float | None = None
    finished: float | None = None
    total: int = 0                         # frames planned
    frames_per_scene: int = 1
    dataset_name: str = "synth"
    options: dict = field(default_factory=dict)
    error: str | None = None
    exit_code: int | None = None
    pgid: int | None = None
    launches: int = 0                      # 2+ means the job was resumed after a restart


@dataclass
class FrameEntry:
    seq: int
    scene: str
    frame: int
    index: int                             # position in the job's plan: scene * frames_per_scene + frame
    seen: float                            # server time the frame was first seen complete

    @property
    def id(self) -> str:
        return f"{self.scene}/{self.frame:05d}"

    def to_json(self) -> dict:
        d = f"dataset/data/{self.scene}/data/"
        return {"seq": self.seq, "id": self.id, "scene": self.scene, "frame": self.frame, "index": self.index,
                "files": {k: d + frame_file(k, self.frame) for k in ("color", "depth", "label", "meta")}}


MAX_FRAMES_LOG_BYTES = 256 << 20


def read_record(p: Path, folder_name: str) -> JobRecord:
    """A job's ``job.json``: a JSON object of JobRecord's fields with their types, the folder's id
    and a known state; anything else is one SynthError naming the file and the field."""
    try:
        d = json.loads(read_text(p, str(p), 1 << 20, confine=False))
    except ValueError as exc:
        raise SynthError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(d, dict):
        raise SynthError(f"{p}: not a job record (a JSON object)")
    kinds = {"id": str, "spec_name": str, "state": str, "created": (int, float), "started": (int, float, type(None)),
             "finished": (int, float, type(None)), "total": int, "frames_per_scene": int, "dataset_name": str,
             "options": dict, "error": (str, type(None)), "exit_code": (int, type(None)),
             "pgid": (int, type(None)), "launches": int}
    for k, v in d.items():
        if k not in kinds:
            raise SynthError(f"{p}: {k}: unknown field of a job record")
        if not isinstance(v, kinds[k]) or isinstance(v, bool):
            raise SynthError(f"{p}: {k}: wrong type ({type(v).__name__})")
    for k in ("id", "spec_name"):
        if k not in d:
            raise SynthError(f"{p}: {k}: missing")
    if d["id"] != folder_name:
        raise SynthError(f"{p}: id: {d['id'][:80]!r} is not the job's folder name")
    if d.get("state", "queued") not in STATES[:-1]:
        raise SynthError(f"{p}: state: {str(d.get('state'))[:40]!r} is not one of {', '.join(STATES[:-1])}")
    if d.get("frames_per_scene", 1) < 1 or d.get("total", 0) < 0:
        raise SynthError(f"{p}: frames_per_scene / total: out of range")
    return JobRecord(**d)
