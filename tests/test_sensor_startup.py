"""The per-pixel set-up computations run in blocks (``synth.camera.SETUP_CHUNK``) so that a
fresh worker does not pay for full-size float64 temporaries; the claim checked here is that the
bytes are those of one pass over the whole image, for every set-up array of the Azure Kinect path
(lens model, depth-camera geometry, depth -> colour transform, ray table), with the hexagon and
the circle masks and with block sizes that split rows.
"""

from __future__ import annotations

import numpy as np
import pytest

from synth.render.raycast import RayGrid
from synth import camera as camera_mod
from synth.sensors import create_sensor, table_cache
from synth.sensors import transform as transform_mod
from synth.camera import AZURE_KINECT_720P, CameraModel

ONE_PASS = 1 << 40
DEFAULT_CHUNK = camera_mod.SETUP_CHUNK


def _one_pass_distort(cam: CameraModel, x, y):
    """The formula over the whole arrays at once (what distort_normalized computed before blocks)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = cam._dist8()
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    return x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x), y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y


def _setup_arrays(name: str) -> dict[str, np.ndarray]:
    """Every set-up array of sensor ``name`` into the 720p colour camera, built from scratch."""
    camera_mod._SETUP_CACHE.clear()
    transform_mod._LUTS.clear()
    s = create_sensor(name)
    g = s.geometry
    out = {f: np.asarray(getattr(g, f)) for f in ("rays", "ray_norm", "unit", "cos_ray", "mask", "map_x", "map_y")}
    rc = g.render_camera
    out["render_camera"] = np.array([rc.width, rc.height, rc.fx, rc.cx, rc.cy])
    grid = RayGrid(s._view_rays())
    out.update({f"grid.{f}": getattr(grid, f) for f in ("x", "y", "ext", "table", "step")})
    colour = CameraModel(**AZURE_KINECT_720P)
    pin, mx, my = camera_mod.render_setup(colour)
    out.update(colour_pin=np.array([pin.width, pin.height, pin.cx, pin.cy]), colour_mx=mx, colour_my=my)
    tr = s.transform_for(colour)
    out.update({f"rr{i}": a for i, a in enumerate(tr.rr)}, lut=tr.lut.map)
    tr._gather_setup()
    q, consts, _ = tr._g
    out.update({f"gather{i}": a for i, a in enumerate(q)}, consts=consts)
    return out


def _assert_same_bytes(a: dict, b: dict):
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
        assert a[k].tobytes() == b[k].tobytes(), k


def test_blocked_distortion_is_the_one_pass_formula_on_a_large_grid():
    cam = CameraModel(**AZURE_KINECT_720P)
    rng = np.random.default_rng(7)
    x, y = rng.uniform(-1.3, 1.3, (911, 1237)), rng.uniform(-1.0, 1.0, (911, 1237))   # 35 blocks, a ragged last one
    assert x.size > 30 * camera_mod.SETUP_CHUNK
    for dt in (np.float64, np.float32):
        xd, yd = cam.distort_normalized(x.astype(dt), y.astype(dt))
        rx, ry = _one_pass_distort(cam, x.astype(dt), y.astype(dt))
        assert xd.dtype == rx.dtype and xd.shape == x.shape
        assert xd.tobytes() == rx.tobytes() and yd.tobytes() == ry.tobytes()


def test_blocked_undistortion_takes_the_same_newton_steps(monkeypatch):
    """All points take the same number of Newton steps (set by the largest error over all blocks):
    the result of a blocked run is that of one pass, NaN inputs (which never converge) included."""
    cam = CameraModel(**AZURE_KINECT_720P)
    rng = np.random.default_rng(3)
    xd, yd = rng.uniform(-0.9, 0.9, 200_000), rng.uniform(-0.6, 0.6, 200_000)
    xd[12345] = np.nan
    res = {}
    for chunk in (ONE_PASS, 4096, 1000):
        monkeypatch.setattr(camera_mod, "SETUP_CHUNK", chunk)
        with np.errstate(all="ignore"):
            res[chunk] = cam.undistort_normalized(xd, yd)
    for chunk in (4096, 1000):
        for a, b in zip(res[ONE_PASS], res[chunk]):
            assert a.tobytes() == b.tobytes()
    x, y = res[ONE_PASS]
    fx, fy = cam.distort_normalized(x, y)
    ok = np.isfinite(xd)
    assert np.abs(fx - xd)[ok].max() < 1e-12 and np.abs(fy - yd)[ok].max() < 1e-12


@pytest.mark.parametrize("name", ["azure_kinect_nfov_unbinned", "azure_kinect_nfov_binned",
                                  "azure_kinect_wfov_binned"])   # hexagon and circle masks (wfov_unbinned: ~25 s)
def test_blocked_setup_arrays_equal_one_pass(monkeypatch, name):
    monkeypatch.setattr(table_cache, "ENABLED", False)        # every table built, none read from a file
    monkeypatch.setattr(camera_mod, "SETUP_CHUNK", ONE_PASS)
    ref = _setup_arrays(name)
    for chunk in (DEFAULT_CHUNK, 3000):   # blocks of whole rows; blocks that split rows (flat blocks)
        monkeypatch.setattr(camera_mod, "SETUP_CHUNK", chunk)
        _assert_same_bytes(ref, _setup_arrays(name))
    camera_mod._SETUP_CACHE.clear()
    transform_mod._LUTS.clear()


def test_unit_rays_are_contiguous_planes():
    """The unit rays are stored as three planes: the ToF kernels read them without copies."""
    g = create_sensor("azure_kinect_nfov_unbinned").geometry
    assert g.unit.shape == (576, 640, 3)
    for i in range(3):
        assert g.unit[..., i].flags.c_contiguous
    assert np.allclose(np.linalg.norm(g.unit, axis=-1), 1.0, atol=1e-6)


@pytest.fixture()
def pool_cache(monkeypatch, tmp_path):
    """The normal pool's cache in an empty folder, the in-process pool forgotten (and restored after)."""
    from synth.sensors import tof
    monkeypatch.setenv("SYNTH_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(tof, "_POOL", None)
    monkeypatch.setattr(table_cache, "ENABLED", True)
    return tof, tmp_path / "sensor_tables"


def _reference_pool(tof) -> np.ndarray:
    """The pool made in one pass: normals x 4096, rounded, clipped, int16 (the generator's stream
    does not depend on the block size)."""
    x = np.random.default_rng(tof._POOL_SEED).standard_normal(tof._POOL_SIZE, dtype=np.float32)
    return np.clip(np.rint(x * np.float32(tof._POOL_SCALE)), -32767, 32767).astype(np.int16)


def _damage(path, how: str) -> None:
    data = bytearray(path.read_bytes())
    if how == "flip":
        data[len(data) // 2] ^= 0x40                # one value in the middle: only the CRC sees it
    elif how == "truncate":
        data = data[: len(data) - 4096]
    else:
        data[:8] = b"xxxxxxxx"                      # not a table file
    path.write_bytes(bytes(data))


def test_normal_pool_cache_is_written_once_and_mapped_with_the_same_bytes(pool_cache):
    tof, folder = pool_cache
    ref = _reference_pool(tof)
    first = tof._normal_pool()                      # generated, then written
    files = sorted(folder.iterdir())
    assert len(files) == 1 and files[0].name.startswith("normal_pool-") and files[0].name.endswith(".tbl")
    assert first.dtype == np.int16 and first.tobytes() == ref.tobytes()
    tof._POOL = None
    second = tof._normal_pool()                     # read back: a mapping of the file, not a copy
    assert second.tobytes() == ref.tobytes()
    assert type(second) is np.ndarray and second.flags.writeable and second.base is not None
    assert sorted(folder.iterdir()) == files        # nothing rewritten, no temporaries left


@pytest.mark.parametrize("damage", ["flip", "truncate", "header"])
def test_damaged_normal_pool_cache_is_replaced(pool_cache, damage):
    tof, folder = pool_cache
    ref = _reference_pool(tof)
    tof._normal_pool()
    path = next(folder.iterdir())
    _damage(path, damage)
    tof._POOL = None
    assert tof._normal_pool().tobytes() == ref.tobytes()      # regenerated, not the damaged file's
    files = list(folder.iterdir())
    assert len(files) == 1 and files[0].stat().st_size > 2 * tof._POOL_SIZE            # rewritten whole
    loaded = table_cache.load(files[0])
    assert loaded is not None and loaded["pool"].tobytes() == ref.tobytes()


def test_unwritable_normal_pool_cache_only_costs_the_generation(pool_cache, tmp_path, monkeypatch):
    tof, _ = pool_cache
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SYNTH_CACHE_DIR", str(blocker))       # sensor_tables/ cannot be made under a file
    assert tof._normal_pool().tobytes() == _reference_pool(tof).tobytes()
    assert blocker.read_text() == "not a folder"


@pytest.fixture()
def table_folder(monkeypatch, tmp_path):
    """The set-up tables' file cache in an empty folder."""
    monkeypatch.setenv("SYNTH_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(table_cache, "ENABLED", True)
    return tmp_path / "sensor_tables"


@pytest.fixture(scope="module")
def built_tables():
    """The set-up arrays built in memory (no cache file read or written)."""
    enabled, table_cache.ENABLED = table_cache.ENABLED, False
    try:
        return _setup_arrays("azure_kinect_nfov_unbinned")
    finally:
        table_cache.ENABLED = enabled


def test_setup_tables_are_cached_in_files_and_mapped_with_the_same_bytes(table_folder, built_tables):
    first = _setup_arrays("azure_kinect_nfov_unbinned")          # built, then written
    files = sorted(table_folder.iterdir())
    assert [f.name.split("-")[0] for f in files] == ["depth_geometry", "distort_lut", "gather"]
    _assert_same_bytes(built_tables, first)
    second = _setup_arrays("azure_kinect_nfov_unbinned")         # read back: mappings of the files
    _assert_same_bytes(built_tables, second)
    for k in ("rays", "mask", "map_x", "lut", "gather0", "consts"):
        assert type(second[k]) is np.ndarray and second[k].flags.writeable and second[k].base is not None, k
    assert sorted(table_folder.iterdir()) == files               # nothing rewritten, no temporaries left
    assert sum(f.stat().st_size for f in files) < 40e6


@pytest.mark.parametrize("damage", ["flip", "truncate", "header"])
def test_damaged_table_file_is_rebuilt(table_folder, built_tables, damage):
    _setup_arrays("azure_kinect_nfov_unbinned")
    path = next(table_folder.glob("gather-*"))
    size = path.stat().st_size
    _damage(path, damage)
    assert table_cache.load(path) is None and not path.exists()      # refused and removed
    _assert_same_bytes(built_tables, _setup_arrays("azure_kinect_nfov_unbinned"))
    assert path.stat().st_size == size and table_cache.load(path) is not None   # rewritten whole


def test_table_key_follows_the_inputs_and_the_source_code(table_folder, tmp_path):
    src = tmp_path / "code.py"
    src.write_text("x = 1\n")
    a = table_cache.path_for("t", (1.0, 2), (str(src),))
    assert table_cache.path_for("t", (1.0, 2), (str(src),)) == a
    assert table_cache.path_for("t", (1.0 + 1e-15, 2), (str(src),)) != a     # every input digit counts
    src.write_text("x = 2\n")                                               # an edit of the code that builds it
    table_cache._source_digest.cache_clear()
    assert table_cache.path_for("t", (1.0, 2), (str(src),)) != a
    table_cache._source_digest.cache_clear()


def test_unwritable_table_cache_only_costs_the_build(table_folder, built_tables, tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("SYNTH_CACHE_DIR", str(blocker))       # sensor_tables/ cannot be made under a file
    _assert_same_bytes(built_tables, _setup_arrays("azure_kinect_nfov_unbinned"))
    assert blocker.read_text() == "not a folder"
