"""Executors: where the workers live. One interface, two implementations.

An :class:`Executor` keeps a set of long-lived workers, each holding a warm
:class:`~render_farm.worker.BatchRenderer`; the coordinator (:mod:`render_farm.job`) gives an
idle worker one task (a batch of frames) at a time and reads back :class:`Event` s. Retries,
quarantine and bookkeeping are the coordinator's, so every executor behaves the same.

- :class:`LocalExecutor` (default): worker processes on this machine (spawned, one thread
  each), which die with the coordinator (parent-death signal plus a watchdog).
- :class:`RayExecutor`: Ray actors on a Ray cluster (``address``) or on a Ray started here.
  One actor per GPU (``num_gpus=1``; the actor's EGL device and Cycles' CUDA device are the
  GPU Ray assigned) on nodes with GPUs, one per CPU core on the others. Actors are owned by the
  driver (not detached), so Ray ends them when the coordinator ends.

Both recycle a worker after ``recycle_frames`` frames or above ``memory_limit_mb`` resident.
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import os
import re
import socket
import time
from dataclasses import dataclass
from multiprocessing.connection import wait as mp_wait

from render_farm.worker import TaskResult, TaskSpec, WorkerConfig, _retire_reason, local_worker_main
from synth.confinement import ENV as CONFINE_ENV
from synth.determinism import pinned_env
from synth.errors import SynthError


@dataclass
class Event:
    kind: str                       # "ready", "done", "failed" (task raised), "lost" (worker died)
    worker: str
    task: int | None = None
    result: TaskResult | None = None
    error: str | None = None
    host: str | None = None
    pid: int | None = None
    device: str | None = None
    node: str | None = None         # with "ready": the Ray node id (host name for local workers)
    retired: str | None = None      # with "done": the worker was recycled (why)
    fatal: bool = False             # with "failed": a SynthError (bad input, full disk) ends the job


class Executor:
    """The interface the coordinator drives."""

    name = "?"
    address: str | None = None

    def start(self, cfg: WorkerConfig, workers: int | None, recycle_frames: int | None,
              memory_limit_mb: float | None) -> int:
        """Begin starting the workers (they report "ready" through :meth:`poll`); returns how many."""
        raise NotImplementedError

    def submit(self, worker: str, task: TaskSpec) -> None:
        raise NotImplementedError

    def warm_on(self, variant: str) -> None:
        """Workers started from now on (replacements of recycled or lost ones) start warm on this
        variant of the job (the one being dispatched)."""
        cfg = getattr(self, "cfg", None)
        if cfg is not None and variant in cfg.parts:
            self.cfg = dataclasses.replace(cfg, first=variant)

    def poll(self, timeout: float) -> list[Event]:
        """Events since the last call, waiting up to ``timeout`` s for the first. A worker that
        cannot start at all raises SynthError (one line)."""
        raise NotImplementedError

    def shutdown(self) -> None:
        raise NotImplementedError


# --- local process pool ----------------------------------------------------------------------

class LocalExecutor(Executor):
    name = "local"

    def __init__(self):
        self.ctx = mp.get_context("spawn")
        self.procs: dict[str, tuple] = {}     # id -> (process, conn)
        self.busy: dict[str, int] = {}        # id -> task id
        self.ready: set[str] = set()
        self.retiring: dict[str, str] = {}
        self.counter = 0
        self.closing = False

    def start(self, cfg, workers, recycle_frames, memory_limit_mb) -> int:
        n = workers or os.cpu_count() or 1
        # llvmpipe and OpenCV threads: the cores shared out (one worker gets them all)
        cfg = dataclasses.replace(cfg, threads=max(1, (os.cpu_count() or 1) // n))
        self.cfg, self.recycle, self.mem = cfg, recycle_frames, memory_limit_mb
        for _ in range(n):
            self._spawn()
        return n

    def _spawn(self) -> None:
        self.counter += 1
        wid = f"local-{self.counter}"
        parent, child = self.ctx.Pipe()
        p = self.ctx.Process(target=local_worker_main, name=f"synth-worker-{self.counter}", daemon=True,
                             args=(child, self.cfg, os.getpid(), self.recycle, self.mem))
        p.start()
        child.close()
        self.procs[wid] = (p, parent)

    def submit(self, worker, task) -> None:
        self.busy[worker] = task.id
        self.ready.discard(worker)
        self.procs[worker][1].send(task)

    def poll(self, timeout) -> list[Event]:
        if not self.procs:
            return []
        by_obj = {}
        for wid, (p, conn) in self.procs.items():
            by_obj[conn] = wid
            by_obj[p.sentinel] = wid
        events: list[Event] = []
        for obj in mp_wait(list(by_obj), timeout):
            wid = by_obj[obj]
            if wid not in self.procs:
                continue
            p, conn = self.procs[wid]
            if obj is conn:
                try:
                    while conn.poll():
                        events.append(self._message(wid, conn.recv()))
                except (EOFError, OSError):
                    pass
                continue
            p.join(1)                                      # the process ended
            try:
                while conn.poll():
                    events.append(self._message(wid, conn.recv()))
            except (EOFError, OSError):
                pass
            del self.procs[wid]
            conn.close()
            task = self.busy.pop(wid, None)
            was_ready = wid in self.ready or wid in self.retiring or task is not None
            self.ready.discard(wid)
            if wid in self.retiring:
                self.retiring.pop(wid)
            elif not self.closing:
                if not was_ready:
                    raise SynthError(f"{self.cfg.name}: a worker process died while starting "
                                     f"(exit {p.exitcode}; out of memory, or the renderer crashed)")
                events.append(Event("lost", wid, task=task, error=f"worker process died (exit {p.exitcode})"))
            if not self.closing:
                self._spawn()
        return events

    def _message(self, wid: str, msg) -> Event:
        kind = msg[0]
        if kind == "start_error":
            raise SynthError(msg[1])
        if kind == "ready":
            self.ready.add(wid)
            return Event("ready", wid, pid=msg[1], host=msg[2], device="cpu", node=msg[2])
        task = self.busy.pop(wid, None)
        if kind == "done":
            if msg[2]:
                self.retiring[wid] = msg[2]
            else:
                self.ready.add(wid)
            return Event("done", wid, task=task, result=msg[1], retired=msg[2])
        self.ready.add(wid)
        return Event("failed", wid, task=task, error=msg[1], fatal=bool(msg[2]))

    def shutdown(self) -> None:
        """Stop every worker now (a frame being written is lost, never half-kept: its files are
        temporaries until renamed, and the next run removes them)."""
        self.closing = True
        for p, conn in self.procs.values():
            p.terminate()
        for p, conn in self.procs.values():
            p.join(5)
            if p.is_alive():
                p.kill()
                p.join(1)
            conn.close()
        self.procs.clear()


# --- Ray -------------------------------------------------------------------------------------

def _ray_actor_class():
    import ray

    @ray.remote(max_restarts=0, max_task_retries=0)
    class RenderActor:
        """A warm renderer on a Ray node; the GPU (if any) is the one Ray assigned."""

        def __init__(self, cfg: WorkerConfig):
            import socket
            self.host, self.pid, self.error = socket.gethostname(), os.getpid(), None
            gpus = ray.get_gpu_ids()
            self.device = "cpu"
            if gpus:
                # Ray sets CUDA_VISIBLE_DEVICES (Cycles sees only this GPU); EGL enumerates every
                # device, so the raster (glcontext) and pyrender contexts are pointed at it too.
                idx = str(int(gpus[0]))
                os.environ["GLCONTEXT_DEVICE_INDEX"] = idx
                os.environ["EGL_DEVICE_ID"] = idx
                self.device = f"gpu{idx}"
            try:
                # a new node compiles the kernels and builds the sensor tables before it takes a task
                # (render_farm/warm.py): its first task then renders at speed, and "ready" means warm
                from render_farm.warm import missing_kernels, warm
                if missing_kernels():
                    warm()
                from render_farm.worker import BatchRenderer
                self.worker = BatchRenderer(cfg)
            except Exception as exc:         # reported by info(), as one line
                self.error = str(exc) if isinstance(exc, SynthError) else f"{type(exc).__name__}: {exc}"

        def info(self):
            return self.error, self.pid, self.host, self.device, ray.get_runtime_context().get_node_id()

        def run(self, task: TaskSpec) -> TaskResult:
            return self.worker.run(task)

    return RenderActor


def _probe_address(address: str, timeout_s: float = 10.0) -> None:
    """A HOST:PORT (or ray://HOST:PORT) address where nothing answers is one SynthError at once;
    ray.init would retry it for minutes. Other forms ('auto') are left to Ray."""
    m = re.fullmatch(r"(?:ray://)?\[?([^\]/]+?)\]?:(\d+)", address.strip())
    if not m:
        return
    host, port = m.group(1), int(m.group(2))
    if not 0 < port < 65536:
        raise SynthError(f"--address {address}: port {port} is not in 1..65535")
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        raise SynthError(f"--address {address}: no Ray cluster answers there "
                         f"({exc.strerror or type(exc).__name__}; start one with 'ray start --head' or "
                         f"leave --address out for a local Ray)") from None


class RayExecutor(Executor):
    name = "ray"

    def __init__(self, address: str | None = None):
        self.address = address
        self.started_ray = False
        self.reaper = None
        self.actors: dict[str, object] = {}
        self.placement: dict[str, dict] = {}
        self.pending: dict = {}             # ObjectRef -> (kind, worker id, task id)
        self.counter = 0

    def start(self, cfg, workers, recycle_frames, memory_limit_mb) -> int:
        import ray
        self.cfg, self.recycle, self.mem = cfg, recycle_frames, memory_limit_mb
        if not ray.is_initialized():
            kw = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
            if self.address:
                _probe_address(self.address)
                ray.init(address=self.address, **kw)
            else:
                # a Ray of our own, as big as the job asks (a cluster is joined with --address)
                from render_farm.reaper import Reaper
                self.reaper = Reaper()          # Ray's node agents outlive a killed driver otherwise
                # address="local": always a new Ray, never one found running on this machine
                ray.init(address="local", num_cpus=workers or os.cpu_count() or 1, **kw)
                self.started_ray = True
        self.Actor = _ray_actor_class()
        slots = self._slots(ray.nodes(), workers)
        if not slots:
            raise SynthError("ray: the cluster has no alive node with a free CPU or GPU")
        for opts in slots:
            self._spawn(opts)
        return len(slots)

    @staticmethod
    def _slots(nodes: list[dict], workers: int | None) -> list[dict]:
        """One worker per GPU on GPU nodes, one per CPU core elsewhere; at most ``workers``,
        spread round-robin over the nodes."""
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy
        per_node = []
        for n in nodes:
            if not n.get("Alive"):
                continue
            res = n.get("Resources", {})
            gpus, cpus = int(res.get("GPU", 0)), int(res.get("CPU", 0))
            strat = NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            if gpus:
                per_node.append([{"num_gpus": 1, "num_cpus": 0, "scheduling_strategy": strat}] * gpus)
            elif cpus:
                per_node.append([{"num_cpus": 1, "scheduling_strategy": strat}] * cpus)
        out = []
        while any(per_node) and (workers is None or len(out) < workers):
            for lst in per_node:
                if lst and (workers is None or len(out) < workers):
                    out.append(lst.pop())
        return out

    def _spawn(self, opts: dict) -> None:
        self.counter += 1
        wid = f"ray-{self.counter}"
        # the numeric pins (synth/determinism.py) reach workers on other nodes, whose environment is
        # their own `ray start`'s, before the actor's process loads numpy
        pins = pinned_env()
        if os.environ.get(CONFINE_ENV) is not None:     # the service's read confinement goes along too
            pins[CONFINE_ENV] = os.environ[CONFINE_ENV]
        if pins:
            opts = dict(opts, runtime_env={"env_vars": pins})
        actor = self.Actor.options(**opts).remote(self.cfg)
        self.actors[wid], self.placement[wid] = actor, opts
        self.pending[actor.info.remote()] = ("ready", wid, None)

    def submit(self, worker, task) -> None:
        self.pending[self.actors[worker].run.remote(task)] = ("task", worker, task.id)

    def poll(self, timeout) -> list[Event]:
        import ray
        from ray.exceptions import GetTimeoutError, RayActorError, RayTaskError
        if not self.pending:
            time.sleep(min(timeout, 0.05))
            return []
        done, _ = ray.wait(list(self.pending), num_returns=1, timeout=timeout)
        if done:
            more, _ = ray.wait([r for r in self.pending if r not in done], num_returns=len(self.pending) - 1,
                               timeout=0) if len(self.pending) > 1 else ([], [])
            done = done + more
        events = []
        for ref in done:
            kind, wid, task = self.pending.pop(ref)
            try:
                value = ray.get(ref, timeout=30)
            except RayActorError as exc:
                if kind == "ready":
                    raise SynthError(f"{self.cfg.name}: a Ray worker died while starting: "
                                     f"{str(exc).splitlines()[0]}") from None
                events.append(Event("lost", wid, task=task, error=f"Ray worker died ({type(exc).__name__})"))
                self._replace(wid)
                continue
            except RayTaskError as exc:
                cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                msg = str(cause) if isinstance(cause, SynthError) else f"{type(cause).__name__}: {cause}"
                events.append(Event("failed", wid, task=task, error=msg.splitlines()[0] if msg else repr(cause),
                                    fatal=isinstance(cause, SynthError)))
                continue
            except GetTimeoutError:
                self.pending[ref] = (kind, wid, task)
                continue
            if kind == "ready":
                error, pid, host, device, node = value
                if error:
                    raise SynthError(error)
                events.append(Event("ready", wid, pid=pid, host=host, device=device, node=node))
                continue
            retire = _retire_reason(value.worker_frames, value.rss_mb, self.recycle, self.mem)
            events.append(Event("done", wid, task=task, result=value, retired=retire))
            if retire:
                self._replace(wid)
        return events

    def _replace(self, wid: str) -> None:
        import ray
        actor = self.actors.pop(wid, None)
        opts = self.placement.pop(wid)
        if actor is not None:
            ray.kill(actor, no_restart=True)
        self._spawn(opts)

    def shutdown(self) -> None:
        import ray
        for actor in self.actors.values():
            try:
                ray.kill(actor, no_restart=True)
            except Exception:
                pass
        self.actors.clear()
        self.pending.clear()
        if self.started_ray:
            ray.shutdown()
        if self.reaper is not None:
            self.reaper.close()


def create_executor(name: str, address: str | None = None) -> Executor:
    if name == "local":
        if address:
            raise SynthError("--address: only with --executor ray")
        return LocalExecutor()
    if name == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise SynthError("--executor ray: Ray is not installed (pip install 'ray[default]')") from None
        return RayExecutor(address)
    raise SynthError(f"--executor: unknown executor {name!r} (choose from local, ray)")
