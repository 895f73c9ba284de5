"""A client of the rendering service (``synth serve``): submit, status, wait, events, download.

```python
from synth.client import Client
c = Client("http://127.0.0.1:8000", token=open("/srv/synth/token").read().strip())
job = c.submit("scene_specs/demo.yaml", frames=12)
for ev in c.events(job):              # server-sent events, no polling
    print(ev.event, ev.data)
c.download(job, "dataset", "out/demo")   # the whole dataset folder (or one file)
```
The token comes from the argument, else ``$SYNTH_TOKEN``, else the file named by
``$SYNTH_TOKEN_FILE``. Errors the server reports become :class:`ServiceError` (a
:class:`~synth.errors.SynthError`, so the CLI prints one line).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import httpx

from synth.errors import ConnectionLost, SynthError


class ServiceError(SynthError):
    def __init__(self, status: int, message: str, field: str | None = None):
        super().__init__(f"server: {status}: {message}")
        self.status, self.message, self.field = status, message, field


@dataclass
class Event:
    event: str
    data: dict
    id: int | None = None


def read_token(token: str | None = None, token_file: str | Path | None = None) -> str:
    if token:
        return token.strip()
    if token_file is None and os.environ.get("SYNTH_TOKEN"):
        return os.environ["SYNTH_TOKEN"].strip()
    token_file = token_file or os.environ.get("SYNTH_TOKEN_FILE")
    if not token_file:
        raise SynthError("no token: pass --token-file, or set SYNTH_TOKEN or SYNTH_TOKEN_FILE")
    try:
        t = Path(token_file).read_text().strip()
    except OSError as exc:
        raise SynthError(f"{token_file}: cannot read the token file ({exc.strerror})") from None
    if not t:
        raise SynthError(f"{token_file}: the token file is empty")
    return t


class Client:
    def __init__(self, url: str, token: str | None = None, token_file: str | Path | None = None,
                 timeout: float = 30.0):
        self.url = url.rstrip("/")
        self.token = read_token(token, token_file)
        self.timeout = timeout
        self._http: httpx.Client | None = None
        self._pid = os.getpid()              # the process that owns self._http

    # pickled into DataLoader workers: the connection pool is made again on the other side
    def __getstate__(self):
        return {"url": self.url, "token": self.token, "timeout": self.timeout}

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._http = None

    @property
    def http(self) -> httpx.Client:
        # a process forked from the one that made the pool (a DataLoader worker under the default
        # 'fork' start) must not share its sockets: two processes reading one connection get each
        # other's responses (a frame's PNG where a JSON page was expected). A pool of its own; the
        # inherited one is dropped, not closed (its sockets are the parent's too).
        if self._http is not None and self._pid != os.getpid():
            self._http = None
        if self._http is None:
            self._http = httpx.Client(base_url=self.url, timeout=self.timeout,
                                      headers={"Authorization": f"Bearer {self.token}"})
            self._pid = os.getpid()
        return self._http

    def close(self) -> None:
        if self._http is not None:
            self._http.close()
            self._http = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def _request(self, method: str, path: str, **kw) -> httpx.Response:
        try:
            r = self.http.request(method, path, **kw)
        except httpx.HTTPError as exc:
            self.close()                 # a fresh connection pool next time (the server may be a new process)
            raise ConnectionLost(f"{self.url}: cannot reach the server ({type(exc).__name__}: {exc})") from None
        if r.status_code >= 400:
            try:
                body = r.json()
                msg, field = body.get("error", r.text), body.get("field")
            except ValueError:
                msg, field = r.text.strip()[:300], None
            raise ServiceError(r.status_code, msg, field)
        return r

    # --- jobs -------------------------------------------------------------------------------
    def submit(self, spec: str | Path | dict, frames: int | None = None, scenes: int | None = None,
               seed: int | None = None, backend: str | None = None, sensor: str | None = None,
               name: str | None = None) -> str:
        """Submit a spec (a YAML file path, YAML text, or a mapping); returns the job id."""
        if isinstance(spec, Path) or (isinstance(spec, str) and "\n" not in spec and spec.endswith((".yaml", ".yml",
                                                                                                   ".json"))):
            p = Path(spec)
            try:
                text = p.read_text()
            except OSError as exc:
                raise SynthError(f"{p}: cannot read the spec ({exc.strerror})") from None
            body_spec, name = text, name or p.name
        else:
            body_spec = spec
        body = {"spec": body_spec, "frames": frames, "scenes": scenes, "seed": seed, "backend": backend,
                "sensor": sensor, "name": name}
        body = {k: v for k, v in body.items() if v is not None}
        return self._request("POST", "/v1/jobs", json=body).json()["id"]

    def jobs(self) -> list[dict]:
        return self._request("GET", "/v1/jobs").json()["jobs"]

    def status(self, job: str) -> dict:
        return self._request("GET", f"/v1/jobs/{job}").json()

    def cancel(self, job: str) -> dict:
        return self._request("DELETE", f"/v1/jobs/{job}").json()

    def frames(self, job: str, after: int = 0, limit: int = 1000) -> dict:
        return self._request("GET", f"/v1/jobs/{job}/frames", params={"after": after, "limit": limit}).json()

    def schema(self) -> dict:
        return self._request("GET", "/v1/schema").json()

    def events(self, job: str, after: int = 0, timeout: float | None = None) -> Iterator[Event]:
        """Server-sent events of a job until its ``end`` event (reconnects from the last frame
        seen if the connection drops); ``timeout`` bounds the whole iteration."""
        deadline = None if timeout is None else time.monotonic() + timeout
        last = after
        for _attempt in range(100):
            try:
                with self.http.stream("GET", f"/v1/jobs/{job}/events", params={"after": last},
                                      timeout=httpx.Timeout(self.timeout, read=30.0)) as r:
                    if r.status_code >= 400:
                        r.read()
                        self._raise(r)
                    ev = {}
                    for line in r.iter_lines():
                        if deadline is not None and time.monotonic() > deadline:
                            raise TimeoutError(f"job {job}: events did not end within {timeout} s")
                        if line == "":
                            if "event" in ev:
                                e = Event(ev["event"], json.loads(ev.get("data", "{}")),
                                          int(ev["id"]) if ev.get("id", "").isdigit() else None)
                                if e.id is not None:
                                    last = e.id
                                yield e
                                if e.event == "end":
                                    return
                            ev = {}
                        elif line.startswith(":"):
                            continue
                        else:
                            k, _, v = line.partition(":")
                            ev[k] = v[1:] if v.startswith(" ") else v
            except (httpx.ReadTimeout, httpx.RemoteProtocolError, httpx.ConnectError):
                if deadline is not None and time.monotonic() > deadline:
                    raise TimeoutError(f"job {job}: events did not end within {timeout} s") from None
                time.sleep(0.5)
        raise SynthError(f"job {job}: the event stream kept dropping")

    def _raise(self, r: httpx.Response):
        try:
            body = r.json()
            raise ServiceError(r.status_code, body.get("error", r.text), body.get("field"))
        except ValueError:
            raise ServiceError(r.status_code, r.text.strip()[:300]) from None

    def wait(self, job: str, timeout: float | None = None) -> dict:
        """Block until the job ends (done, failed or cancelled); returns its final status."""
        for ev in self.events(job, timeout=timeout):
            if ev.event == "end":
                break
        return self.status(job)

    # --- files ------------------------------------------------------------------------------
    def files(self, job: str, under: str = "") -> list[str]:
        return self._request("GET", f"/v1/jobs/{job}/files", params={"under": under} if under else None
                             ).json()["files"]

    def file(self, job: str, path: str) -> bytes:
        return self._request("GET", f"/v1/jobs/{job}/files/{path}").content

    def download(self, job: str, path: str, dest: str | Path) -> Path:
        """One file to ``dest``, or a folder of the job (e.g. ``dataset``) into folder ``dest``."""
        from synth.fileio import atomic_write_bytes, ensure_dir
        dest = Path(dest)
        try:
            listed = self.files(job, path)
        except ServiceError as exc:
            if exc.status != 404:
                raise
            listed = []
        if not listed:
            ensure_dir(dest.parent)
            atomic_write_bytes(dest, self.file(job, path))
            return dest
        prefix = path.rstrip("/") + "/"
        for rel in listed:
            target = dest / rel[len(prefix):]
            ensure_dir(target.parent)
            atomic_write_bytes(target, self.file(job, rel))
        return dest
