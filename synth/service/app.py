"""The HTTP API (FastAPI), versioned under ``/v1``; the status page at ``/``.

Every endpoint except ``GET /v1/health`` and the status page's HTML shell (which holds no data;
its requests carry the token) requires ``Authorization: Bearer <token>``; a missing or wrong
token is 401 with a JSON error. Request bodies over the configured size are 413.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import secrets
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from fastapi import FastAPI, Query, Request
from fastapi.responses import FileResponse, HTMLResponse, JSONResponse, StreamingResponse

from synth.confinement import confined
from synth.errors import SynthError
from synth.service.confine import confine_params_file, confine_spec, read_roots
from synth.service.store import JobStore, QueueFull


@dataclass
class Limits:
    max_body_bytes: int = 1_000_000
    max_frames_per_job: int = 100_000
    max_queued: int = 32


@dataclass
class ServiceConfig:
    root: Path
    token: str
    assets_roots: list[Path] = field(default_factory=list)
    limits: Limits = field(default_factory=Limits)
    max_running: int = 1
    workers: int | None = None
    generate_args: list[str] = field(default_factory=list)


class ApiError(Exception):
    def __init__(self, status: int, message: str, field: str | None = None):
        super().__init__(message)
        self.status, self.message, self.field = status, message, field


def _error(status: int, message: str, field: str | None = None, headers: dict | None = None) -> JSONResponse:
    body = {"error": message}
    if field is not None:
        body["field"] = field
    return JSONResponse(body, status_code=status, headers=headers)


OPEN_PATHS = {"/v1/health", "/", "/favicon.ico"}


class GuardMiddleware:
    """Pure-ASGI guard in front of everything: bearer token, then the body-size limit."""

    def __init__(self, app, token: str, max_body: int):
        self.app, self.token, self.max_body = app, token.encode(), max_body

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        if scope["path"] not in OPEN_PATHS:
            auth = headers.get(b"authorization", b"")
            given = auth[7:].strip() if auth[:7].lower() == b"bearer " else b""
            if not given or not secrets.compare_digest(given, self.token):
                resp = _error(401, "missing bearer token" if not given else "invalid bearer token",
                              headers={"WWW-Authenticate": "Bearer"})
                return await resp(scope, receive, send)
        length = headers.get(b"content-length")
        if length is not None:
            try:
                too_big = int(length) > self.max_body
            except ValueError:
                return await _error(400, "bad Content-Length")(scope, receive, send)
            if too_big:
                return await _error(413, f"request body over the limit of {self.max_body} bytes")(
                    scope, receive, send)
        seen = 0
        started = False

        class TooLarge(Exception):
            pass

        async def limited_receive():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_body:
                    raise TooLarge()
            return msg

        async def tracked_send(msg):
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, limited_receive, tracked_send)
        except TooLarge:
            if not started:
                await _error(413, f"request body over the limit of {self.max_body} bytes")(scope, receive, send)


_FIELD = re.compile(r"^[^:]+: ([A-Za-z_<][^:]*?): ")


def _spec_error(exc: SynthError) -> ApiError:
    msg = str(exc)
    m = _FIELD.match(msg)
    field = getattr(exc, "field", None) or (m.group(1) if m else None)
    return ApiError(422, msg, field)


def _parse_body(body: bytes, content_type: str, query: dict) -> tuple[object, dict, str]:
    """(spec data, options, spec name) from a JSON envelope or a bare YAML/JSON spec."""
    try:
        text = body.decode()
    except UnicodeDecodeError:
        raise ApiError(422, "spec: body is not UTF-8 text", "<root>") from None
    options = {k: query[k] for k in ("frames", "scenes", "seed", "backend", "sensor", "name") if k in query}
    if "json" in content_type:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ApiError(422, f"spec: invalid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}",
                           "<root>") from None
        if isinstance(data, dict) and "spec" in data:
            options.update({k: v for k, v in data.items() if k != "spec"})
            data = data["spec"]
    else:
        data = text
    name = str(options.pop("name", None) or "spec.yaml")
    if not re.fullmatch(r"[A-Za-z0-9_.-]{1,100}", name):
        raise ApiError(422, f"name: {name!r}: a spec name is letters, digits, '_', '.', '-'", "name")
    if isinstance(data, str):
        data = _load_yaml(data, name)
    return data, options, name


def _load_yaml(text: str, name: str):
    """The loader behind `synth validate` (safe types, no duplicate keys, bounded aliases)."""
    from synth.spec.load import read_yaml
    try:
        return read_yaml(text, name)
    except SynthError as exc:
        raise _spec_error(exc) from None


_INT_OPTS = ("frames", "scenes", "seed")


def _options(options: dict) -> dict:
    out = {}
    unknown = set(options) - {"frames", "scenes", "seed", "backend", "sensor"}
    if unknown:
        k = sorted(unknown)[0]
        raise ApiError(422, f"{k}: unknown option (options: frames, scenes, seed, backend, sensor)", k)
    for k, v in options.items():
        if v is None:
            continue
        if k in _INT_OPTS:
            try:
                v = int(v)
            except (TypeError, ValueError):
                raise ApiError(422, f"{k}: must be an integer, not {v!r}", k) from None
            if k in ("frames", "scenes") and v < 1:
                raise ApiError(422, f"{k}: must be >= 1", k)
        elif not isinstance(v, str):
            raise ApiError(422, f"{k}: must be a string", k)
        out[k] = v
    return out


def validate_submission(data, options: dict, name: str, cfg: ServiceConfig):
    """The same checks as `synth validate`, after confinement of the spec's paths.
    Returns (spec, total frames)."""
    from render_farm.preflight import check_spec
    from synth.spec.plan import plan_frames
    from synth.spec import parse_spec, with_overrides
    from synth.spec.load import inline_params_file
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ApiError(422, f"{name}: <root>: a spec must be a mapping of fields, not {type(data).__name__}", "<root>")
    opts = _options(options)
    try:
        with confined(read_roots(cfg.assets_roots)):
            data = confine_params_file(data, cfg.assets_roots, name)
            # sensor.params_file (already confined and absolute) is inlined as `synth validate` does
            data = inline_params_file(data, Path(cfg.assets_roots[0] if cfg.assets_roots else cfg.root) / name)
            spec = parse_spec(data, name)
            spec = with_overrides(spec, name, scenes=opts.get("scenes"), seed=opts.get("seed"),
                                  backend=opts.get("backend"), sensor=opts.get("sensor"))
            # every path field of the final spec (the sensor's parameters included) confined and absolute
            spec = parse_spec(confine_spec(spec, cfg.assets_roots, name), name)
            if spec.sweep:
                raise ApiError(422, f"{name}: sweep: the service runs one dataset per job; submit each "
                                    "variant as its own job", "sweep")
            check_spec(spec, name)
    except SynthError as exc:
        raise _spec_error(exc) from None
    total = len(plan_frames(spec, opts.get("frames")))
    if total > cfg.limits.max_frames_per_job:
        raise ApiError(422, f"{name}: frames: {total} frames exceed this server's limit of "
                            f"{cfg.limits.max_frames_per_job} per job", "frames")
    return spec, opts, total


def create_app(cfg: ServiceConfig, store: JobStore | None = None) -> FastAPI:
    store = store or JobStore(cfg.root, max_running=cfg.max_running, workers=cfg.workers,
                              read_roots=read_roots(cfg.assets_roots),
                              generate_args=cfg.generate_args)

    from contextlib import asynccontextmanager

    @asynccontextmanager
    async def lifespan(app):
        store.start()
        yield
        await asyncio.to_thread(store.stop)

    app = FastAPI(title="synth rendering service", version="1", openapi_url=None, docs_url=None,
                  redoc_url=None, lifespan=lifespan)
    app.state.store = store
    app.add_middleware(GuardMiddleware, token=cfg.token, max_body=cfg.limits.max_body_bytes)

    @app.exception_handler(ApiError)
    async def _api_error(request, exc: ApiError):
        return _error(exc.status, exc.message, exc.field)

    def job_or_404(jid: str):
        job = store.get(jid)
        if job is None:
            raise ApiError(404, f"no job {jid!r}")
        return job

    @app.get("/v1/health")
    def health() -> dict:
        """Liveness (no token needed)."""
        return {"ok": True}

    @app.get("/v1/openapi.json", include_in_schema=False)
    def openapi() -> dict:
        return app.openapi()

    @app.get("/v1/schema")
    def schema() -> dict:
        """The spec's JSON Schema (what `synth schema` prints)."""
        from synth.spec.schema import Spec
        return Spec.model_json_schema()

    @app.post("/v1/jobs", status_code=201, responses={422: {"description": "bad spec (error, field)"},
                                                      413: {"description": "body over the limit"},
                                                      429: {"description": "queue full"}})
    async def submit(request: Request) -> JSONResponse:
        """Submit a spec: a YAML or JSON body (options as query parameters), or a JSON envelope
        ``{"spec": <mapping or YAML text>, "frames": N, "scenes": N, "seed": S, "backend": B,
        "sensor": S, "name": "file.yaml"}``. Validated like `synth validate`; 201 with the job."""
        body = await request.body()
        data, options, name = _parse_body(body, request.headers.get("content-type", ""),
                                          dict(request.query_params))
        spec, opts, total = await asyncio.to_thread(validate_submission, data, options, name, cfg)
        spec_yaml = yaml.safe_dump(spec.model_dump(mode="json"), sort_keys=False)
        try:
            job = await asyncio.to_thread(store.create, name, spec_yaml, total, spec.dataset.frames_per_scene,
                                          spec.dataset.name, opts, cfg.limits.max_queued)
        except QueueFull as exc:
            raise ApiError(429, str(exc)) from None
        return JSONResponse(job.to_json(), status_code=201, headers={"Location": f"/v1/jobs/{job.rec.id}"})

    @app.get("/v1/jobs")
    def list_jobs() -> dict:
        """Every job, oldest first: state, frames done/total, frames/s, ETA, failures."""
        return {"jobs": [j.to_json() for j in store.list()]}

    @app.get("/v1/jobs/{jid}")
    def get_job(jid: str) -> dict:
        return job_or_404(jid).to_json()

    @app.delete("/v1/jobs/{jid}")
    async def cancel_job(jid: str) -> dict:
        """Cancel: a queued job at once; a running one's process group is interrupted (complete
        frames stay valid and indexed) and killed if it has not stopped within 5 s."""
        job = job_or_404(jid)
        await asyncio.to_thread(store.cancel, job)
        return job.to_json()

    @app.get("/v1/jobs/{jid}/frames")
    def frames(jid: str, after: int = Query(0, ge=0), limit: int = Query(1000, ge=1, le=10000)) -> dict:
        """Completed frames with sequence number > ``after``, in the order they completed."""
        job = job_or_404(jid)
        with store.lock:
            items = job.frames[after: after + limit]
            state = job.rec.state
            settled = job.settled
            n = len(job.frames)
        return {"job": jid, "state": state, "frames_done": n, "frames_total": job.rec.total,
                "frames": [e.to_json() for e in items],
                "next": items[-1].seq if items else after,
                "complete": settled and after + len(items) >= n}

    @app.get("/v1/jobs/{jid}/files")
    def list_files(jid: str, under: str = "") -> dict:
        """Paths of the job's files (relative to its folder), optionally below ``under``."""
        job = job_or_404(jid)
        base = _confined(job.folder, under) if under else job.folder.resolve()
        if not base.is_dir():
            raise ApiError(404, f"{under}: no such folder in job {jid}")
        root = job.folder.resolve()
        out = sorted(str(p.relative_to(root)) for p in base.rglob("*")
                     if p.is_file() and not p.name.startswith(".") and _inside(p, root))
        return {"job": jid, "files": out}

    @app.get("/v1/jobs/{jid}/files/{path:path}")
    def get_file(jid: str, path: str):
        """Any file of the job, confined to the job's folder."""
        job = job_or_404(jid)
        p = _confined(job.folder, path)
        if not p.is_file():
            raise ApiError(404, f"{path}: no such file in job {jid}")
        return FileResponse(p)

    @app.get("/v1/jobs/{jid}/events")
    async def events(jid: str, request: Request, after: int = Query(0, ge=0)):
        """Server-sent events: ``frame`` (each completed frame; the SSE id is its sequence
        number, so Last-Event-ID resumes), ``progress`` (on each change), and a final ``end``."""
        job = job_or_404(jid)
        last_id = request.headers.get("last-event-id")
        if last_id and last_id.isdigit():
            after = max(after, int(last_id))
        return StreamingResponse(_event_stream(store, job, request, after), media_type="text/event-stream",
                                 headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"})

    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def status_page() -> HTMLResponse:
        from synth.service.page import render_page
        return HTMLResponse(render_page(cfg))

    return app


def _inside(p: Path, root: Path) -> bool:
    real = Path(os.path.realpath(p))
    return real == root or root in real.parents


def _confined(folder: Path, rel: str) -> Path:
    root = folder.resolve()
    parts = Path(rel).parts
    if Path(rel).is_absolute() or ".." in parts or "\x00" in rel:
        raise ApiError(404, f"{rel}: not a path inside the job's folder")
    p = root / rel
    if not _inside(p, root):
        raise ApiError(404, f"{rel}: not a path inside the job's folder")
    return p


async def _event_stream(store: JobStore, job, request: Request, after: int):
    last_progress = None
    last_beat = time.monotonic()
    while True:
        if await request.is_disconnected():
            return
        with store.lock:
            new = job.frames[after:]
            settled = job.settled
            n = len(job.frames)
        for e in new:
            yield f"id: {e.seq}\nevent: frame\ndata: {json.dumps(e.to_json())}\n\n"
            after = e.seq
        info = job.to_json()
        progress = {k: info[k] for k in ("state", "frames_done", "frames_total", "frames_per_second",
                                         "eta_seconds", "failures")}
        key = (progress["state"], progress["frames_done"], tuple(progress["failures"]))
        if key != last_progress:
            yield f"event: progress\ndata: {json.dumps(progress)}\n\n"
            last_progress = key
        if settled and after >= n:
            yield f"event: end\ndata: {json.dumps(progress)}\n\n"
            return
        if time.monotonic() - last_beat > 15:
            yield ": keep-alive\n\n"
            last_beat = time.monotonic()
        await asyncio.sleep(0.05)
