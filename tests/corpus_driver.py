"""Runs synth commands in one process for the bad-input corpus (tests/test_bad_inputs.py).

    python tests/corpus_driver.py '[["validate", "s.yaml"], ["generate", "s.yaml", "--out", "o"]]'

prints one JSON line per command: exit code, stderr, seconds and the process's peak RSS (MB)
so far. An exception that escapes ``synth.cli.main`` is reported as exit code 1 with its
traceback in stderr, exactly what a user would see.
"""

from __future__ import annotations

import contextlib
import io
import json
import resource
import sys
import time
import traceback


def run(argv: list[str]) -> dict:
    from synth.cli import main
    err, out = io.StringIO(), io.StringIO()
    t0 = time.perf_counter()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(out):
        try:
            rc = main(argv)
        except SystemExit as exc:
            rc = exc.code if isinstance(exc.code, int) else 1
        except BaseException:
            traceback.print_exc()
            rc = 1
    rss = max(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss, resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)
    return {"argv": argv, "rc": rc, "stderr": err.getvalue(), "stdout": out.getvalue(),
            "seconds": time.perf_counter() - t0, "rss_mb": rss / 1024}


if __name__ == "__main__":
    for argv in json.loads(sys.argv[1]):
        print(json.dumps(run(argv)), flush=True)
