"""Processes die with their coordinator, even after ``kill -9``.

Ray's head processes (GCS, raylet) and its actors end with the driver that started them, but its
per-node agents (``ray::DashboardAgent``, ``ray::RuntimeEnvAgent``) outlive a killed driver,
re-parented to init. The coordinator therefore starts this small reaper next to it: it holds the
read end of a pipe whose write end only the coordinator has, notes the coordinator's descendants
once a second, and when the pipe closes (the coordinator ended, however) it terminates - then
kills - every noted process still running (matched by pid *and* start time, never a reused pid).

    python render_farm/reaper.py COORDINATOR_PID FD      (standard library only)
"""

from __future__ import annotations

import os
import select
import signal
import subprocess
import sys
import time


def _table() -> dict[int, tuple[int, str]]:
    """pid -> (ppid, start time) of every process."""
    out = {}
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat") as f:
                rest = f.read().rsplit(")", 1)[1].split()
            out[int(name)] = (int(rest[1]), rest[19])
        except (OSError, IndexError, ValueError):
            continue
    return out


def _descendants(root: int, table: dict[int, tuple[int, str]]) -> dict[int, str]:
    children: dict[int, list[int]] = {}
    for pid, (ppid, _) in table.items():
        children.setdefault(ppid, []).append(pid)
    out, stack = {}, [root]
    while stack:
        for c in children.get(stack.pop(), []):
            if c not in out and c != os.getpid():
                out[c] = table[c][1]
                stack.append(c)
    return out


def _kill(noted: dict[int, str]) -> None:
    for sig, wait in ((signal.SIGTERM, 3.0), (signal.SIGKILL, 1.0)):
        live = [p for p, st in noted.items() if _table().get(p, (0, None))[1] == st]
        if not live:
            return
        for p in live:
            try:
                os.kill(p, sig)
            except OSError:
                pass
        end = time.time() + wait
        while time.time() < end and any(_table().get(p, (0, None))[1] == noted[p] for p in live):
            time.sleep(0.1)


def main(coordinator: int, fd: int) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    noted: dict[int, str] = {}
    while True:
        r, _, _ = select.select([fd], [], [], 1.0)
        if r and not os.read(fd, 1):
            break                                  # EOF: the coordinator is gone
        if not os.path.exists(f"/proc/{coordinator}"):
            break
        noted.update(_descendants(coordinator, _table()))
    _kill(noted)


class Reaper:
    """Start the reaper for this process. :meth:`close` (or this process dying) makes it clean up."""

    def __init__(self):
        r, self.w = os.pipe()
        os.set_inheritable(self.w, False)
        self.proc = subprocess.Popen([sys.executable, os.path.abspath(__file__), str(os.getpid()), str(r)],
                                     pass_fds=(r,), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True, cwd="/")
        os.close(r)

    def close(self, timeout: float = 10.0) -> None:
        if self.w is not None:
            os.close(self.w)
            self.w = None
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                pass


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]))
