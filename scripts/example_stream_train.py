"""A minimal training loop fed by frames while a job renders (numpy only; for the README).

The "model" is deliberately tiny: a linear regressor from each visible object's label mask
(its pixel count and box height, normalised) to the object's distance from the camera
(the z of its ground-truth pose), trained by SGD on frames as the service produces them.
The point is the data path: FrameStream yields every frame of the running job exactly once,
with colour, depth in metres, labels, poses, intrinsics and distortion as numpy arrays.

    synth serve --root /srv/synth &                       # prints where the token is
    SYNTH_TOKEN_FILE=/srv/synth/token python scripts/example_stream_train.py \
        --server http://127.0.0.1:8000 --spec scene_specs/demo.yaml
    # or an existing job (--job ID), or a dataset folder on disk (--dataset DIR)
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synth.stream import FrameStream  # noqa: E402


def features(fr: dict) -> tuple[np.ndarray, np.ndarray]:
    """Per visible object: [1, 1/sqrt(area fraction), fx / box height / 100] -> pose z (metres)."""
    label, K = fr["label"], fr["intrinsic"]
    h, w = label.shape
    xs, ys = [], []
    for oid in fr["objects"]:
        m = label == oid
        n = int(m.sum())
        if n < 30:
            continue
        rows = np.flatnonzero(m.any(1))
        box_h = rows[-1] - rows[0] + 1
        xs.append([1.0, 1.0 / np.sqrt(n / (h * w)) / 10, K[0, 0] / box_h / 100])
        ys.append(fr["poses"][int(oid)][2, 3])
    return np.asarray(xs, float).reshape(-1, 3), np.asarray(ys, float)


def train(stream, lr: float = 0.05, log_every: int = 10) -> np.ndarray:
    wts = np.zeros(3)
    losses = []
    for step, fr in enumerate(stream, 1):
        x, y = features(fr)
        if not len(y):
            continue
        err = x @ wts - y
        wts -= lr * (x.T @ err) / len(y)          # one SGD step per frame
        losses.append(float(np.mean(err ** 2)))
        if step % log_every == 0:
            print(f"frame {step:5d} ({fr['id']}): mse {np.mean(losses[-log_every:]):.4f} m^2, "
                  f"depth range {fr['depth'][fr['depth'] > 0].min():.2f}-{fr['depth'].max():.2f} m", flush=True)
    if losses:
        print(f"trained on {step} frames: first mse {np.mean(losses[:log_every]):.4f}, "
              f"last mse {np.mean(losses[-log_every:]):.4f} m^2")
    return wts


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", help="service URL")
    ap.add_argument("--token-file", help="token file (default $SYNTH_TOKEN / $SYNTH_TOKEN_FILE)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--spec", help="submit this spec and train on it while it renders")
    src.add_argument("--job", help="train on an existing job")
    src.add_argument("--dataset", help="train on a dataset folder on disk")
    ap.add_argument("--frames", type=int, help="with --spec: render only the first N frames")
    ap.add_argument("--shuffle-buffer", type=int, default=16)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--log-every", type=int, default=10)
    a = ap.parse_args(argv)
    if a.dataset:
        stream = FrameStream(a.dataset, shuffle_buffer=a.shuffle_buffer, seed=a.seed)
    else:
        if not a.server:
            ap.error("--server is needed with --spec or --job")
        from synth.client import Client
        c = Client(a.server, token_file=a.token_file)
        job = a.job or c.submit(Path(a.spec), frames=a.frames)
        print(f"training on job {job}", flush=True)
        stream = FrameStream(c, job, shuffle_buffer=a.shuffle_buffer, seed=a.seed)
    w = train(stream, log_every=a.log_every)
    print("weights", np.round(w, 4).tolist())
    return 0


if __name__ == "__main__":
    sys.exit(main())
