"""The library format's readers (ground floor): ``classes.txt`` (names, id = line number) and
``objects/objectids.csv`` (explicit ids), as a library or a dataset in the unified layout holds
them. The writers are the dataset layer's (:mod:`synth.dataset.layout`)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

from synth.confinement import read_text
from synth.errors import SynthError

JPEG_QUALITY = 90
"""Quality of the layout's ``NNNNN_color.jpg`` unless a spec (``outputs.jpeg_quality``) or an import
says otherwise: DTTD's. One default, here on the ground floor so the spec and the writer share it."""


def read_classes(root: str | Path, required: bool = True) -> list[str]:
    """The object names of a library or dataset, in ``classes.txt`` order: id = line number
    (1-based). The one reader of the class list; a blank line inside the list is an error (it
    would shift every later id), trailing blank lines are ignored. ``required=False``: a folder
    without the file has no classes yet."""
    path = Path(root) / "classes.txt"
    if not path.is_file():
        if required:
            raise SynthError(f"{Path(root)}: not a library or dataset in the unified layout (no classes.txt)")
        return []
    lines = read_text(path, str(path)).splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    names = []
    for i, line in enumerate(lines, start=1):
        if not line.strip():
            raise SynthError(f"{path}: line {i}: empty object name (ids are line numbers)")
        names.append(line.strip())
    return names


def read_object_ids(csv_path: str | Path) -> dict[int, str]:
    """An ``objectids.csv`` ("id,name" header, then one "ID,NAME" row per object) as {id: name}."""
    csv_path = Path(csv_path)
    out: dict[int, str] = {}
    try:
        rows = list(csv.reader(io.StringIO(read_text(csv_path, str(csv_path)), newline="")))
    except csv.Error as exc:
        raise SynthError(f"{csv_path}: not a CSV table ({exc})") from None
    for n, row in enumerate(rows, start=1):
        if not row or (n == 1 and row[0].strip().lower() == "id"):
            continue
        try:
            i = int(row[0])
        except ValueError:
            raise SynthError(f"{csv_path}: line {n}: id {row[0]!r} is not an integer") from None
        if len(row) < 2 or not row[1].strip():
            raise SynthError(f"{csv_path}: line {n}: id {i} has no name")
        if i < 1 or i > 65535 or i in out:
            raise SynthError(f"{csv_path}: line {n}: id {i} is {'repeated' if i in out else 'outside 1..65535'}")
        out[i] = row[1].strip()
    return out


def object_table(root: str | Path) -> dict[int, str]:
    """Layout object id -> name: ``objects/objectids.csv`` ("id,name") where the dataset has one
    (ids need not be consecutive), else ``classes.txt`` (id = line number)."""
    root = Path(root)
    csv_path = root / "objects" / "objectids.csv"
    if csv_path.is_file():
        return read_object_ids(csv_path)
    if not (root / "classes.txt").is_file():
        raise SynthError(f"{root}: not a dataset in the unified layout (no classes.txt or objects/objectids.csv)")
    return dict(enumerate(read_classes(root), start=1))
