"""The raster backend's passes: the same geometry whatever is asked for."""

from __future__ import annotations

import numpy as np

from conftest import SMALL, merge
from synth.assets import AssetLibrary
from synth.render import create_renderer
from synth.sampling.frame import FrameSampler
from synth.scene import Pass
from synth.spec import parse_spec


def test_passes_share_one_rasterisation():
    spec = parse_spec(merge(SMALL, {"camera": {"distortion": []}}), "t.yaml")
    sampler = FrameSampler(spec, AssetLibrary.load(), "t.yaml")
    r = create_renderer("raster")
    fr = sampler.frame(0, 0)
    full = r.render(fr, sampler.camera, passes=frozenset({Pass.RGB, Pass.NORMALS, Pass.IR, Pass.AMODAL}))
    lean = r.render(fr, sampler.camera, passes=frozenset({Pass.NORMALS, Pass.IR}))
    plain = r.render(fr, sampler.camera)
    for out in (lean, plain):
        assert np.array_equal(out.depth, full.depth) and np.array_equal(out.ids, full.ids)
    assert np.array_equal(lean.normals, full.normals) and np.array_equal(lean.ir, full.ir)
    assert lean.rgb is None and full.rgb.mean() > 20 and np.array_equal(plain.rgb, full.rgb)
    # unit normals facing the camera wherever there is geometry; IR reflectivity in [0, 1]
    m = full.depth > 0
    n = full.normals[m]
    assert np.allclose(np.linalg.norm(n, axis=1), 1, atol=1e-3)
    assert ((0 <= full.ir[m]) & (full.ir[m] <= 1)).all()
    # amodal masks contain the visible pixels of each object
    for iid, mask in full.amodal.items():
        vis = full.ids == iid
        assert (mask[vis] == 1).all() and mask.sum() >= vis.sum()
    r.close()
