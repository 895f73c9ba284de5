"""A real `synth serve` process on a free loopback port, for the service tests."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from conftest import REPO, SMALL, merge

from synth.service.store import group_alive  # noqa: F401 (the tests import it from here)


def spec_yaml(over: dict | None = None) -> str:
    import yaml
    return yaml.safe_dump(merge(SMALL, over or {}), sort_keys=False)


class Server:
    def __init__(self, root: Path, *extra: str, env: dict | None = None, prefix: list[str] | None = None):
        self.root = Path(root)
        self.prefix = list(prefix or [])      # e.g. setpriv ... to run the server as another user
        self.env = env
        self.extra = [str(e) for e in extra]
        self.port = 0
        self.url = ""
        self.proc: subprocess.Popen | None = None
        self.starts = 0

    def start(self, timeout: float = 60, port: int = 0) -> "Server":
        """Start on a free loopback port (--port 0: the server binds it and prints which), or on
        ``port`` (a restart where clients expect it)."""
        import re
        self.starts += 1
        self.log_path = self.root.parent / f"serve-{self.root.name}-{self.starts}.log"
        self.log = open(self.log_path, "ab")
        self.proc = subprocess.Popen(
            [*self.prefix, sys.executable, "-m", "synth.cli", "serve", "--root", str(self.root), "--port", str(port),
             "--workers", "1", *self.extra], cwd=REPO, stdout=self.log, stderr=subprocess.STDOUT,
            start_new_session=True, env={**os.environ, **(self.env or {})})
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"synth serve exited with {self.proc.returncode}: {self.read_log()[-2000:]}")
            m = re.search(r"serving http://127\.0\.0\.1:(\d+) ", self.read_log())
            if m:
                self.port = int(m.group(1))
                self.url = f"http://127.0.0.1:{self.port}"
                try:
                    if httpx.get(self.url + "/v1/health", timeout=1).status_code == 200:
                        return self
                except httpx.HTTPError:
                    pass
            time.sleep(0.2)
        raise AssertionError("synth serve did not answer within the timeout")

    def read_log(self) -> str:
        return self.log_path.read_text(errors="replace")

    @property
    def token(self) -> str:
        return (self.root / "token").read_text().strip()

    def client(self):
        from synth.client import Client
        return Client(self.url, token=self.token)

    def kill(self) -> None:
        """SIGKILL the server alone (its job children see their parent die)."""
        os.kill(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def terminate(self, timeout: float = 30) -> None:
        """A graceful stop (SIGTERM), as a service manager does it."""
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout)
        self.log.close()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)
        kill_job_groups(self.root)
        self.log.close()


def job_pgids(root: Path) -> list[int]:
    out = []
    for p in (Path(root) / "jobs").glob("*/job.json"):
        try:
            rec = json.loads(p.read_text())
        except ValueError:                       # a damaged record (the broken-job tests write them)
            continue
        pg = rec.get("pgid") if isinstance(rec, dict) else None
        if isinstance(pg, int) and pg > 0:
            out.append(pg)
    return out


def kill_job_groups(root: Path) -> None:
    """Leave nothing running: every job's process group recorded under root."""
    for pg in job_pgids(root):
        if group_alive(pg):
            try:
                cmd = Path(f"/proc/{pg}/cmdline").read_bytes()
            except OSError:
                continue
            if str(root).encode() in cmd:
                os.killpg(pg, signal.SIGKILL)


def wait_for(pred, timeout: float, what: str, step: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")
