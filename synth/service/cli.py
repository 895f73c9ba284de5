"""`synth serve`, `synth submit`, `synth jobs`."""

from __future__ import annotations

import argparse
import json
import os
import secrets
import sys
from pathlib import Path

from synth.confinement import read_text
from synth.errors import SynthError

DEFAULT_SERVER = "http://127.0.0.1:8000"


def ensure_token(root: Path, token_file: str | None) -> tuple[str, Path]:
    """The server's token: ``token_file`` if given, else ROOT/token, created at first start
    with mode 0600 (never rewritten, never readable by others)."""
    if token_file:
        p = Path(token_file)
        if not p.exists():
            raise SynthError(f"{p}: --token-file: cannot read (No such file or directory)")
        t = read_text(p, f"{p}: --token-file", 4096, confine=False).strip()
        mode = p.stat().st_mode & 0o777
        if mode & 0o077:
            print(f"synth: warning: {p}: --token-file is readable by others (mode {mode:04o}): whoever can read "
                  f"it can submit and cancel jobs; chmod 600 it", file=sys.stderr, flush=True)
        if len(t) < 16:
            raise SynthError(f"{p}: --token-file: the token must be at least 16 characters")
        return t, p
    p = root / "token"
    if p.is_file():
        if p.stat().st_mode & 0o077:
            os.chmod(p, 0o600)
        t = p.read_text().strip()
        if t:
            return t, p
        p.unlink()
    t = secrets.token_urlsafe(32)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(t + "\n")
    return t, p


def cmd_serve(args) -> int:
    import uvicorn
    from synth.fileio import ensure_dir
    from synth.service.app import Limits, ServiceConfig, create_app
    root = Path(args.root).resolve()
    ensure_dir(root)
    roots = []
    for r in args.assets_root or []:
        p = Path(r).resolve()
        if not p.is_dir():
            raise SynthError(f"{r}: --assets-root: not a folder")
        roots.append(p)
    gen_args = []
    if args.executor or args.address:
        if args.executor:
            gen_args += ["--executor", args.executor]
        if args.address:
            gen_args += ["--address", args.address]
    for name, v in (("--max-body-bytes", args.max_body_bytes), ("--max-frames", args.max_frames),
                    ("--max-queued", args.max_queued), ("--max-running", args.max_running)):
        if v < 1:
            raise SynthError(f"{name}: must be >= 1")
    import fcntl
    lock = open(root / ".serve.lock", "a+")     # one server per root: two would run each job twice
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        lock.seek(0)
        raise SynthError(f"{root}: --root is served by another synth serve (pid {lock.read().strip() or '?'})") from None
    lock.truncate(0)
    lock.write(f"{os.getpid()}\n")
    lock.flush()
    token, token_path = ensure_token(root, args.token_file)
    cfg = ServiceConfig(root=root, token=token, assets_roots=roots,
                        limits=Limits(args.max_body_bytes, args.max_frames, args.max_queued),
                        max_running=args.max_running, workers=args.workers, generate_args=gen_args)
    import socket
    try:                                       # bound here: a busy port is one line, and --port 0 works
        info = socket.getaddrinfo(args.host, args.port, type=socket.SOCK_STREAM)[0]
        sock = socket.socket(info[0], socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(info[4])
    except OSError as exc:
        raise SynthError(f"--host {args.host} --port {args.port}: cannot listen ({exc.strerror or exc})") from None
    port = sock.getsockname()[1]
    app = create_app(cfg)
    print(f"synth: serving http://{args.host}:{port} (jobs under {root / 'jobs'}); token in {token_path}",
          flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print("synth: warning: plain HTTP beyond loopback - put a TLS proxy in front; the token travels in "
              "every request", flush=True)
    uvicorn.Server(uvicorn.Config(app, log_level=args.log_level, access_log=False,
                                  timeout_graceful_shutdown=5)).run(sockets=[sock])
    return 0


def _client(args):
    from synth.client import Client
    return Client(args.server, token_file=args.token_file)


def cmd_submit(args) -> int:
    c = _client(args)
    jid = c.submit(Path(args.spec), frames=args.frames, scenes=args.scenes, seed=args.seed, backend=args.backend,
                   sensor=args.sensor)
    print(jid, flush=True)
    if not args.wait:
        return 0
    st = c.wait(jid)
    print(f"synth: job {jid} {st['state']}: {st['frames_done']}/{st['frames_total']} frames"
          + (f"; {st['error']}" if st.get("error") else ""))
    return 0 if st["state"] == "done" else 1


def cmd_jobs(args) -> int:
    c = _client(args)
    if args.cancel:
        st = c.cancel(args.cancel)
        print(f"synth: job {st['id']} {st['state']}: {st['frames_done']}/{st['frames_total']} frames")
        return 0
    rows = [c.status(args.job)] if args.job else c.jobs()
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    for j in rows:
        fps = f"{j['frames_per_second']:.2f} f/s" if j.get("frames_per_second") else "-"
        eta = f"ETA {j['eta_seconds']:.0f} s" if j.get("eta_seconds") is not None else ""
        print(f"{j['id']}  {j['state']:9s} {j['frames_done']:6d}/{j['frames_total']:<6d} {fps:>12s} {eta}  "
              f"{j['spec']}" + (f"  error: {j['error']}" if j.get("error") else ""))
    return 0


def _client_args(p) -> None:
    p.add_argument("--server", default=os.environ.get("SYNTH_SERVER", DEFAULT_SERVER),
                   help=f"service URL (default $SYNTH_SERVER or {DEFAULT_SERVER})")
    p.add_argument("--token-file", help="file holding the token (default $SYNTH_TOKEN, then $SYNTH_TOKEN_FILE)")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="the rendering service: HTTP API, status page, job queue")
    p.add_argument("--root", required=True, help="folder for the jobs (one sub-folder each) and the token")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000, help="0: any free port (printed)")
    p.add_argument("--executor", choices=("local", "ray"), help="passed to each job's `synth generate`")
    p.add_argument("--address", help="Ray cluster address, passed to `synth generate`")
    p.add_argument("--token-file", help="use this token instead of creating ROOT/token")
    p.add_argument("--assets-root", action="append", metavar="DIR",
                   help="folder submitted specs may reference (repeatable; default: none, bundled assets only)")
    p.add_argument("--max-body-bytes", type=int, default=1_000_000, help="largest request body (413 above)")
    p.add_argument("--max-frames", type=int, default=100_000, help="most frames per job")
    p.add_argument("--max-queued", type=int, default=32, help="most jobs waiting (429 above)")
    p.add_argument("--max-running", type=int, default=1, help="jobs rendering at once")
    p.add_argument("--workers", type=int, help="worker processes per job (default: all cores)")
    p.add_argument("--log-level", default="warning")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("submit", help="submit a spec to a rendering service; prints the job id")
    p.add_argument("spec")
    _client_args(p)
    p.add_argument("--frames", type=int)
    p.add_argument("--scenes", type=int)
    p.add_argument("--seed", type=int)
    p.add_argument("--backend")
    p.add_argument("--sensor")
    p.add_argument("--wait", action="store_true", help="follow the job's events until it ends")
    p.set_defaults(func=cmd_submit)

    p = sub.add_parser("jobs", help="list a rendering service's jobs (or one; or cancel one)")
    p.add_argument("job", nargs="?")
    _client_args(p)
    p.add_argument("--cancel", metavar="JOB")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_jobs)
