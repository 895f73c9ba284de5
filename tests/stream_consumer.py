"""A training process's side of a stream, run by tests/test_stream_restart.py as a subprocess:
reads job JOB of the server at URL (token in $SYNTH_TOKEN) through FrameStream - directly, or
through a torch DataLoader with --workers N - and prints each frame's id on a line as it
arrives, then ``done <frames> reconnects <n>``; exit 0 when the stream ended normally.

    python tests/stream_consumer.py URL JOB [--workers N] [--shuffle B] [--seed S]
"""

from __future__ import annotations

import argparse
import sys

from synth.client import Client
from synth.stream import FrameStream


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("job")
    ap.add_argument("--workers", type=int, default=0)
    ap.add_argument("--shuffle", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    stream = FrameStream(Client(a.url), a.job, shuffle_buffer=a.shuffle, seed=a.seed, timeout=900,
                         reconnect_s=120)
    n = 0
    if a.workers:
        import torch
        assert isinstance(stream, torch.utils.data.IterableDataset)
        loader = torch.utils.data.DataLoader(stream, batch_size=None, num_workers=a.workers,
                                             collate_fn=lambda fr: (fr["id"], float(fr["depth"].mean())))
        for fid, _ in loader:
            print(fid, flush=True)
            n += 1
    else:
        for fr in stream:
            print(fr["id"], flush=True)
            n += 1
    print(f"done {n} reconnects {stream.reconnects}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
