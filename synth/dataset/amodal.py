"""Amodal masks of a layout dataset's frames for the exporters: the dataset's own amodal pass,
else rendered from its models at the meta poses."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from synth.camera import CameraModel, Distorter
from synth.dataset.layout import frame_file
from synth.dataset.objects import model_file
from synth.errors import SynthError
from synth.render import create_renderer
from synth.scene import Environment, FrameScene, ObjectInstance, Pass


class AmodalSource:
    """Amodal masks of a layout frame, in the frame's own (possibly distorted) image.

    The dataset's amodal pass (``NNNNN_amodal_<id>.png``) where it has one for every object;
    otherwise the objects are rendered from ``objects/<name>/`` at the meta poses through the
    renderer interface (``amodal`` pass), pinhole with margin, then distorted with the pipeline's
    own :class:`~synth.camera.Distorter` (nearest) - what the pipeline would have written.
    """

    def __init__(self, root: Path, table: dict[int, str], backend: str = "raster"):
        self.root, self.table, self.backend = Path(root), table, backend
        self._renderer = None
        self._distorters: dict = {}
        self.rendered = 0

    def masks(self, scene: str, frame: int, meta: dict, W: int, H: int) -> dict[int, np.ndarray]:
        d = self.root / "data" / scene / "data"
        objs = [int(i) for i in meta["objects"]]
        files = {i: d / frame_file("amodal", frame, i) for i in objs}
        if all(p.is_file() for p in files.values()):
            out = {}
            for i, p in files.items():
                m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if m is None or m.shape != (H, W):
                    raise SynthError(f"{p}: unreadable amodal mask or wrong size")
                out[i] = (m > 0).astype(np.uint8)
            return out
        return self.render(meta, W, H)

    def render(self, meta: dict, W: int, H: int) -> dict[int, np.ndarray]:
        K = np.asarray(meta["intrinsic"], float)
        dist = tuple(float(x) for x in meta.get("distortion") or ())
        cam = CameraModel(int(W), int(H), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), dist)
        dis = self._distorters.get(cam)
        if dis is None:
            dis = self._distorters[cam] = Distorter(cam)
        objs = []
        for k, oid in enumerate(sorted(int(i) for i in meta["objects"]), start=1):
            name = self.table.get(oid)
            path = model_file(self.root, name) if name else None
            if path is None:
                raise SynthError(f"{self.root}: object {oid} ({name}) has no model in objects/ to render "
                                 "its amodal mask from")
            objs.append(ObjectInstance(k, oid, name, path, np.asarray(meta["object_poses"][str(oid)], float)))
        scene = FrameScene(0, 0, 0, cam, np.eye(4), tuple(objs), (), (), Environment(None))
        if self._renderer is None:
            self._renderer = create_renderer(self.backend)
        out = self._renderer.render(scene, dis.source, passes=frozenset({Pass.AMODAL}))   # no colour
        self.rendered += 1
        return {o.class_id: dis.nearest(out.amodal[o.instance_id]) for o in objs}

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
