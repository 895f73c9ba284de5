"""Reading scan files (OBJ+MTL, GLB/glTF, PLY) into a :class:`ScanMesh`, and writing
the repaired OBJ.

Every user-facing problem raises :class:`synth.errors.SynthError` with one line that
names the file (and the field), e.g. ``scan.mtl: map_Kd: texture 'a.png' not found``.
"""

from __future__ import annotations

import json
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from synth.errors import SynthError
from synth.meshfix.mesh import ScanMesh

#: Files with more faces than this are refused before they are loaded.
DEFAULT_MAX_FACES = 2_000_000
SUPPORTED = (".obj", ".glb", ".gltf", ".ply")

Image.MAX_IMAGE_PIXELS = 16384 * 16384


def quick_face_count(path: Path) -> int | None:
    """Face count read from the header (PLY, glTF) or a byte scan (OBJ), without parsing.

    Returns None where the format gives no cheap count.
    """
    suffix = path.suffix.lower()
    if suffix == ".ply":
        with open(path, "rb") as fh:
            head = fh.read(65536)
        end = head.find(b"end_header")
        if not head.startswith(b"ply") or end < 0:
            raise SynthError(f"{path.name}: header: not a PLY file (no 'ply' ... 'end_header')")
        m = re.search(rb"element\s+face\s+(\d+)", head[:end])
        return int(m.group(1)) if m else 0
    if suffix == ".obj":
        data = path.read_bytes()
        return data.count(b"\nf ") + (1 if data.startswith(b"f ") else 0)
    if suffix in (".glb", ".gltf"):
        doc = _gltf_json(path)
        total = 0
        for mesh in doc.get("meshes", []):
            for prim in mesh.get("primitives", []):
                acc = prim.get("indices")
                if acc is not None:
                    total += int(doc["accessors"][acc]["count"]) // 3
                else:
                    pos = prim.get("attributes", {}).get("POSITION")
                    if pos is not None:
                        total += int(doc["accessors"][pos]["count"]) // 3
        return total
    return None


def _gltf_json(path: Path) -> dict:
    raw = path.read_bytes()
    try:
        if path.suffix.lower() == ".glb":
            magic, _, _ = struct.unpack_from("<4sII", raw, 0)
            if magic != b"glTF":
                raise ValueError("bad magic")
            length, kind = struct.unpack_from("<II", raw, 12)
            if kind != 0x4E4F534A:
                raise ValueError("first chunk is not JSON")
            return json.loads(raw[20 : 20 + length])
        return json.loads(raw)
    except (ValueError, struct.error, UnicodeDecodeError) as exc:
        raise SynthError(f"{path.name}: header: not a glTF file ({exc})") from None


def check_input(path: Path, max_faces: int = DEFAULT_MAX_FACES) -> int | None:
    """Cheap checks before loading: exists, supported, non-empty, not too many faces."""
    if not path.exists():
        raise SynthError(f"{path}: no such file")
    if path.is_dir():
        raise SynthError(f"{path}: is a directory, expected a mesh file")
    if path.suffix.lower() not in SUPPORTED:
        raise SynthError(
            f"{path.name}: format: unsupported extension '{path.suffix}' "
            f"(expected one of {', '.join(SUPPORTED)})"
        )
    if path.stat().st_size == 0:
        raise SynthError(f"{path.name}: empty file")
    count = quick_face_count(path)
    if count is not None and count > max_faces:
        raise SynthError(
            f"{path.name}: faces: {count:,} faces is more than the limit of {max_faces:,}; "
            "decimate the scan first or raise --max-faces"
        )
    return count


def load_scan(path: Path, max_faces: int = DEFAULT_MAX_FACES,
              require_texture: bool = True) -> tuple[ScanMesh, str]:
    """Load a scan. Returns the mesh and the source convention: 'obj', 'ply' or 'gltf'.

    glTF content is returned as stored (Y-up); axis conversion is the caller's job.
    ``require_texture``: a missing or unreadable texture of an OBJ is an error; when
    False the mesh is loaded without colour and ``mesh.texture_problem`` says why.
    """
    path = Path(path)
    check_input(path, max_faces)
    suffix = path.suffix.lower()
    if suffix == ".obj":
        mesh, kind = load_obj(path, require_texture), "obj"
    elif suffix in (".glb", ".gltf"):
        mesh, kind = _load_trimesh(path), "gltf"
    else:
        mesh, kind = _load_trimesh(path), "ply"
    if mesh.n_faces == 0:
        raise SynthError(f"{path.name}: faces: the file contains no faces")
    if mesh.n_faces > max_faces:
        raise SynthError(f"{path.name}: faces: {mesh.n_faces:,} faces is more than the limit of {max_faces:,}")
    if not np.isfinite(mesh.vertices).all():
        raise SynthError(f"{path.name}: vertices: non-finite coordinates (NaN or inf)")
    return mesh, kind


# --------------------------------------------------------------------------- OBJ


def _resolve_texture(ref: str, mtl_path: Path, key: str) -> Path:
    """Find a texture named in an MTL: as written, relative to the MTL, or by basename
    next to it (scanner exports often carry absolute paths from the scanning machine)."""
    ref = ref.strip().strip('"')
    candidates = [Path(ref), mtl_path.parent / ref]
    base = re.split(r"[\\/]", ref)[-1]
    candidates.append(mtl_path.parent / base)
    for cand in candidates:
        try:
            if cand.is_file():
                return cand
        except OSError:
            continue
    lower = base.lower()
    for cand in mtl_path.parent.iterdir():
        if cand.name.lower() == lower and cand.is_file():
            return cand
    raise SynthError(
        f"{mtl_path.name}: {key}: texture '{ref}' not found (also looked for '{base}' "
        f"in {mtl_path.parent})"
    )


def _parse_mtl(mtl_path: Path, obj_name: str, problems: list[str] | None = None) -> dict[str, dict]:
    """Materials of an MTL file: name -> {'map_Kd': Path | None, 'Kd': (r,g,b)}.

    A texture that cannot be found raises, or, with ``problems`` given, is recorded
    there and the material is left without ``map_Kd``."""
    if not mtl_path.is_file():
        raise SynthError(f"{obj_name}: mtllib: material file '{mtl_path.name}' not found")
    materials: dict[str, dict] = {}
    current: dict | None = None
    for line in mtl_path.read_text(errors="replace").splitlines():
        parts = line.strip().split(maxsplit=1)
        if not parts or parts[0].startswith("#"):
            continue
        key = parts[0]
        value = parts[1] if len(parts) > 1 else ""
        if key == "newmtl":
            current = materials.setdefault(value.strip(), {"map_Kd": None, "Kd": None, "ignored": []})
        elif current is None:
            continue
        elif key == "Kd":
            try:
                current["Kd"] = tuple(float(x) for x in value.split()[:3])
            except ValueError:
                raise SynthError(f"{mtl_path.name}: Kd: not three numbers: '{value}'") from None
        elif key.lower() == "map_kd":
            # drop options such as "-s 1 1 1" / "-bm 0.5"; the file name is what remains
            tokens = value.split()
            while tokens and tokens[0].startswith("-") and len(tokens) > 1:
                tokens = tokens[2:] if tokens[0] not in ("-s", "-o", "-t") else tokens[4:]
            ref = " ".join(tokens) if tokens else value
            try:
                current["map_Kd"] = _resolve_texture(ref, mtl_path, "map_Kd")
            except SynthError as exc:
                if problems is None:
                    raise
                problems.append(str(exc))
        elif key.lower().startswith("map_") or key.lower() in ("bump", "norm", "disp", "refl"):
            current["ignored"].append(key)
    return materials


def load_obj(path: Path, require_texture: bool = True) -> ScanMesh:
    """A small, fast OBJ reader: v, vt, f (polygons fan-triangulated), mtllib, usemtl.

    ``require_texture=False``: a texture that is missing or unreadable is not an error:
    the mesh comes without colour (no texture, no material colours) and
    ``mesh.texture_problem`` holds the one-line reason."""
    try:
        text = path.read_text(errors="strict")
    except UnicodeDecodeError:
        raise SynthError(f"{path.name}: not a text OBJ file (binary content)") from None
    rows = _ObjRows.scan(text)
    if not rows.v:
        raise SynthError(f"{path.name}: vertices: no 'v' lines, not an OBJ mesh")
    if not rows.faces:
        raise SynthError(f"{path.name}: faces: the file contains no faces")
    vertices, colors, uvs = _vertex_tables(rows, path.name)
    faces, tri_t, mat_of_face = _triangulate(rows, len(vertices), len(uvs), path.name)
    mesh = ScanMesh(vertices=vertices, faces=faces, vertex_colors=colors)
    materials: dict[str, dict] = {}
    problems: list[str] | None = None if require_texture else []
    for lib in rows.mtllibs:
        materials.update(_parse_mtl(_resolve_mtl(lib, path), path.name, problems))
    for mat in materials.values():
        if mat["ignored"]:
            mesh.notes.append(f"ignored extra texture maps: {', '.join(sorted(set(mat['ignored'])))}")
    _colour_from_materials(mesh, path.name, rows.mat_names, materials, uvs, tri_t, mat_of_face, problems)
    return mesh


@dataclass
class _ObjRows:
    """The lines of an OBJ file that matter, by kind (numbers still text)."""

    v: list[str] = field(default_factory=list)
    vt: list[str] = field(default_factory=list)
    faces: list[list[str]] = field(default_factory=list)     # index tokens of each polygon
    face_mat: list[int] = field(default_factory=list)        # material index of each polygon (-1: none)
    mat_names: list[str] = field(default_factory=list)       # in order of first use
    mtllibs: list[str] = field(default_factory=list)

    @classmethod
    def scan(cls, text: str) -> "_ObjRows":
        rows, mat_index, current = cls(), {}, -1
        for line in text.splitlines():
            if line.startswith("v "):
                rows.v.append(line[2:])
            elif line.startswith("vt "):
                rows.vt.append(line[3:])
            elif line.startswith("f "):
                rows.faces.append(line[2:].split())
                rows.face_mat.append(current)
            elif line.startswith("usemtl"):
                name = line[6:].strip()
                if name not in mat_index:
                    mat_index[name] = len(rows.mat_names)
                    rows.mat_names.append(name)
                current = mat_index[name]
            elif line.startswith("mtllib"):
                rows.mtllibs.append(line[6:].strip())
        return rows


def _vertex_tables(rows: _ObjRows, name: str) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """(vertices (n, 3), vertex colours (n, 3) uint8 or None, uvs (m, 2)) from the v / vt lines; a
    ``v x y z r g b`` colour in 0-1 or 0-255."""
    try:
        ncol = len(rows.v[0].split())
        flat = np.array(" ".join(rows.v).split(), dtype=np.float64)
        if ncol in (3, 4, 6, 7) and flat.size == ncol * len(rows.v):
            table = flat.reshape(len(rows.v), ncol)
        else:
            table = np.array([[float(x) for x in r.split()[:3]] for r in rows.v])
            ncol = 3
        colors = None
        if ncol >= 6:
            c = table[:, 3:6] if ncol == 6 else table[:, 4:7]
            colors = np.clip(np.round(c * (255.0 if c.max() <= 1.0 else 1.0)), 0, 255).astype(np.uint8)
        uvs = (np.array([[float(x) for x in r.split()[:2]] for r in rows.vt]).reshape(-1, 2)
               if rows.vt else np.zeros((0, 2)))
    except ValueError as exc:
        raise SynthError(f"{name}: v/vt: unreadable number ({exc})") from None
    return table[:, :3].copy(), colors, uvs


def _triangulate(rows: _ObjRows, nv: int, nt: int, name: str) -> tuple[np.ndarray, list, np.ndarray]:
    """Fan-triangulated faces (k, 3), their uv indices (-1: none given; empty without uvs) and
    material index per triangle; negative (relative) indices resolved."""
    tri_v: list[tuple[int, int, int]] = []
    tri_t: list[tuple[int, int, int]] = []
    tri_m: list[int] = []
    has_uv = nt > 0
    try:
        for toks, mat in zip(rows.faces, rows.face_mat):
            if len(toks) < 3:
                continue
            vi = []
            ti = []
            for tok in toks:
                parts = tok.split("/")
                a = int(parts[0])
                vi.append(a - 1 if a > 0 else nv + a)
                if has_uv:
                    if len(parts) > 1 and parts[1]:
                        b = int(parts[1])
                        ti.append(b - 1 if b > 0 else nt + b)
                    else:
                        ti.append(-1)
            for k in range(1, len(vi) - 1):
                tri_v.append((vi[0], vi[k], vi[k + 1]))
                if has_uv:
                    tri_t.append((ti[0], ti[k], ti[k + 1]))
                tri_m.append(mat)
    except ValueError as exc:
        raise SynthError(f"{name}: f: unreadable face index ({exc})") from None
    faces = np.array(tri_v, dtype=np.int64).reshape(-1, 3)
    if faces.size and (faces.min() < 0 or faces.max() >= nv):
        raise SynthError(f"{name}: f: face index out of range (file has {nv} vertices)")
    return faces, tri_t, np.array(tri_m, dtype=np.int64)


def _colour_from_materials(mesh: ScanMesh, name: str, mat_names: list[str], materials: dict[str, dict],
                           uvs: np.ndarray, tri_t: list, mat_of_face: np.ndarray,
                           problems: list[str] | None) -> None:
    """The mesh's colour from its materials: the textures tiled into one (with each triangle's
    wedge uvs), or the materials' Kd baked into vertex colours; one unusable texture leaves the
    mesh untextured with ``texture_problem`` set (``problems`` given) or raises."""
    nt = len(uvs)
    has_uv = nt > 0
    textured = [n for n in mat_names if materials.get(n, {}).get("map_Kd")]
    if has_uv and textured and not problems:
        ti_arr = np.array(tri_t, dtype=np.int64).reshape(-1, 3)
        missing = (ti_arr < 0) | (ti_arr >= nt)
        wedge = uvs[np.clip(ti_arr, 0, max(nt - 1, 0))]
        wedge[missing] = 0.0
        images = []
        for mat_name in mat_names:
            m = materials.get(mat_name, {})
            if m.get("map_Kd"):
                try:
                    images.append(_read_image(m["map_Kd"], f"{name}: map_Kd"))
                except SynthError as exc:
                    if problems is None:
                        raise
                    problems.append(str(exc))
            else:
                kd = m.get("Kd") or (0.5, 0.5, 0.5)
                images.append(np.full((8, 8, 3), np.round(np.array(kd) * 255), dtype=np.uint8))
        if not problems:
            texture, wedge = _tile_textures(images, wedge, mat_of_face)
            mesh.wedge_uv = wedge
            mesh.texture = texture
            mesh.notes.append("texture: " + ", ".join(str(materials[n]["map_Kd"]) for n in textured))
    if problems:
        # one unusable texture makes the colour inconsistent: the model goes untextured
        mesh.texture_problem = problems[0]
        mesh.notes.append("texture unusable, repaired untextured: " + "; ".join(problems))
    elif mat_names and materials and mesh.vertex_colors is None and not (has_uv and textured):
        # colour-only materials: bake Kd into vertex colours
        kd = np.array([materials.get(n, {}).get("Kd") or (0.5, 0.5, 0.5) for n in mat_names])
        fc = np.round(kd[np.maximum(mat_of_face, 0)] * 255).astype(np.uint8)
        vc = np.full((len(mesh.vertices), 3), 128, dtype=np.uint8)
        vc[mesh.faces.reshape(-1)] = fc.repeat(3, axis=0)
        mesh.vertex_colors = vc


def _resolve_mtl(ref: str, obj_path: Path) -> Path:
    base = re.split(r"[\\/]", ref.strip())[-1]
    for cand in (Path(ref), obj_path.parent / ref, obj_path.parent / base):
        if cand.is_file():
            return cand
    raise SynthError(f"{obj_path.name}: mtllib: material file '{ref}' not found next to the OBJ")


def _read_image(path: Path, what: str) -> np.ndarray:
    try:
        with Image.open(path) as im:
            return np.asarray(im.convert("RGB")).copy()
    except (OSError, ValueError) as exc:
        raise SynthError(f"{what}: cannot read texture '{path.name}' ({exc})") from None


def _tile_textures(
    images: list[np.ndarray], wedge: np.ndarray, mat_of_face: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One texture for all materials: images side by side, UVs remapped into their tile."""
    if len(images) == 1:
        return images[0], wedge
    height = max(im.shape[0] for im in images)
    tiles = [np.asarray(Image.fromarray(im).resize((max(1, round(im.shape[1] * height / im.shape[0])), height)))
             for im in images]
    widths = np.array([t.shape[1] for t in tiles], dtype=np.float64)
    offsets = np.concatenate([[0.0], np.cumsum(widths)[:-1]])
    total = widths.sum()
    out = wedge.copy()
    mats = np.maximum(mat_of_face, 0)
    frac = np.mod(wedge[..., 0], 1.0)
    out[..., 0] = (offsets[mats][:, None] + frac * widths[mats][:, None]) / total
    out[..., 1] = np.mod(wedge[..., 1], 1.0)
    return np.concatenate(tiles, axis=1), out


# ----------------------------------------------------------------- glTF and PLY


def _load_trimesh(path: Path) -> ScanMesh:
    import trimesh

    try:
        loaded = trimesh.load(str(path), process=False, maintain_order=True)
    except Exception as exc:  # trimesh raises many kinds for malformed files
        raise SynthError(f"{path.name}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    if isinstance(loaded, trimesh.Scene):
        geoms = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    elif isinstance(loaded, trimesh.Trimesh):
        geoms = [loaded]
    else:
        geoms = []
    geoms = [g for g in geoms if len(g.faces)]
    if not geoms:
        raise SynthError(f"{path.name}: faces: the file contains no triangle faces")
    parts: list[ScanMesh] = []
    for g in geoms:
        v = np.asarray(g.vertices, dtype=np.float64)
        f = np.asarray(g.faces, dtype=np.int64)
        part = ScanMesh(vertices=v, faces=f)
        vis = g.visual
        if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None and len(vis.uv) == len(v):
            img = None
            mat = vis.material
            for attr in ("baseColorTexture", "image"):
                img = getattr(mat, attr, None)
                if img is not None:
                    break
            if img is not None:
                part.texture = np.asarray(img.convert("RGB")).copy()
                part.wedge_uv = np.asarray(vis.uv, dtype=np.float64)[f]
            else:
                base = getattr(mat, "baseColorFactor", None)
                if base is not None:
                    part.vertex_colors = np.tile(np.asarray(base[:3], dtype=np.uint8), (len(v), 1))
        elif getattr(vis, "kind", None) == "vertex":
            part.vertex_colors = np.asarray(vis.vertex_colors)[:, :3].astype(np.uint8)
        parts.append(part)
    return _concatenate(parts)


def _concatenate(parts: list[ScanMesh]) -> ScanMesh:
    if len(parts) == 1:
        return parts[0]
    offsets = np.cumsum([0] + [p.n_vertices for p in parts[:-1]])
    vertices = np.concatenate([p.vertices for p in parts])
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets)])
    out = ScanMesh(vertices=vertices, faces=faces)
    if any(p.texture is not None for p in parts):
        images, wedges, mats = [], [], []
        for i, p in enumerate(parts):
            if p.texture is not None:
                images.append(p.texture)
                wedges.append(p.wedge_uv)
            else:
                images.append(np.full((8, 8, 3), 128, dtype=np.uint8))
                wedges.append(np.full((p.n_faces, 3, 2), 0.5))
            mats.append(np.full(p.n_faces, i))
        out.texture, out.wedge_uv = _tile_textures(images, np.concatenate(wedges), np.concatenate(mats))
    elif any(p.vertex_colors is not None for p in parts):
        out.vertex_colors = np.concatenate([
            p.vertex_colors if p.vertex_colors is not None else np.full((p.n_vertices, 3), 128, np.uint8)
            for p in parts])
    return out


# ----------------------------------------------------------------------- writing


def write_obj(path: Path, vertices: np.ndarray, faces: np.ndarray, uv: np.ndarray,
              uv_faces: np.ndarray, texture_name: str) -> None:
    """Write ``path`` (.obj) and its .mtl; ``uv`` are per-UV-vertex, ``uv_faces`` index them."""
    name = path.stem
    mtl = path.with_suffix(".mtl")
    mtl.write_text(
        f"# synth repair\nnewmtl {name}\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
        f"map_Kd {texture_name}\n"
    )
    fv = faces + 1
    ft = uv_faces + 1
    f_block = np.stack([fv[:, 0], ft[:, 0], fv[:, 1], ft[:, 1], fv[:, 2], ft[:, 2]], axis=1)
    with open(path, "w") as fh:
        fh.write(f"# synth repair: {len(vertices)} vertices, {len(faces)} faces, metres, Z up\n")
        fh.write(f"mtllib {mtl.name}\n")
        fh.write(_rows("v %.7f %.7f %.7f\n", vertices))
        fh.write(_rows("vt %.6f %.6f\n", uv))
        fh.write(f"usemtl {name}\n")
        fh.write(_rows("f %d/%d %d/%d %d/%d\n", f_block))


def _rows(fmt: str, table: np.ndarray) -> str:
    """Format every row of ``table`` with ``fmt`` in one C-level % operation."""
    values = table.tolist()
    flat = [x for row in values for x in row]
    return (fmt * len(values)) % tuple(flat)
