"""A job's inputs and its run record: every file a spec's frames read (models, their MTL and
textures, background images, environment maps) with its sha256, and the fingerprint that a
folder's later runs must match (a folder of another spec, or whose inputs changed, is refused)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from synth import __version__
from synth.assets.registry import BUNDLED
from synth.spec import content_fingerprint


def input_files(library, sampler) -> list[Path]:
    """Every file whose content decides the frames or objects/: each asset's model, material,
    textures, points and model info; the background textures; the environment maps."""
    files: list[Path] = []
    for a in library:
        files.append(a.mesh_path)
        if a.mesh_path.suffix.lower() == ".obj":
            mtl = a.mesh_path.with_suffix(".mtl")
            if mtl.is_file():
                files.append(mtl)
                for line in mtl.read_text(errors="replace").splitlines():
                    parts = line.split()
                    if parts and parts[0].lower().startswith("map_") and (a.mesh_path.parent / parts[-1]).is_file():
                        files.append(a.mesh_path.parent / parts[-1])
        for extra in (a.points_path, a.mesh_path.parent / "model_info.json"):
            if extra is not None and extra.is_file():
                files.append(extra)
    for pool in sampler.pools.values():
        files.extend(pool)
    files.extend(sampler.envs)
    seen, out = set(), []
    for f in files:
        r = Path(f).resolve()
        if r not in seen:
            seen.add(r)
            out.append(r)
    return out


def _input_key(path: Path) -> str:
    try:
        return "bundled:" + path.relative_to(BUNDLED.resolve()).as_posix()
    except ValueError:
        return str(path)


def hash_inputs(files: list[Path]) -> dict[str, str]:
    out = {}
    for f in files:
        h = hashlib.sha256()
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
        out[_input_key(f)] = h.hexdigest()
    return dict(sorted(out.items()))


def run_fingerprint(spec, name: str, library, sampler) -> dict:
    return {"content": content_fingerprint(spec), "spec": name, "synth": __version__,
            "spec_json": spec.model_dump(mode="json"), "inputs": hash_inputs(input_files(library, sampler))}
