"""A child process that runs :mod:`synth.meshfix.worker` functions.

One ``spawn`` worker is reused for consecutive calls (importing PyMeshLab costs about
a second) and replaced after anything went wrong in it: a failed filter can leave
PyMeshLab unusable for the rest of that process.
"""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable

from synth.meshfix import worker
from synth.meshfix.worker import MeshState, StepRecord


class ChildError(RuntimeError):
    """A worker call failed (exception in the child, or the child died)."""


class ChildRunner:
    """Runs worker functions in a fresh-on-failure spawn child. Use as a context manager."""

    def __init__(self) -> None:
        self._pool: ProcessPoolExecutor | None = None
        self.restarts = 0

    def __enter__(self) -> "ChildRunner":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _ensure(self) -> ProcessPoolExecutor:
        if self._pool is None:
            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
        return self._pool

    def recycle(self) -> None:
        """Discard the current child; the next call starts a new one."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
            self.restarts += 1

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None

    def call(self, fn: Callable[..., Any], *args: Any, **kwargs: Any) -> Any:
        """Run ``fn(*args, **kwargs)`` in the child; raise :class:`ChildError` on failure."""
        try:
            return self._ensure().submit(fn, *args, **kwargs).result()
        except BrokenProcessPool as exc:
            self._pool = None
            self.restarts += 1
            raise ChildError(f"worker process died ({exc})") from None
        except Exception as exc:
            self.recycle()
            raise ChildError(f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from exc

    def run_steps(
        self,
        state: MeshState,
        steps: list[tuple[str, dict[str, Any]]],
        fallbacks: dict[str, tuple[str, dict[str, Any]]] | None = None,
    ) -> tuple[MeshState, list[StepRecord]]:
        """Run a step list, continuing in a fresh child after a failed step.

        A failed step is skipped (or replaced by its entry in ``fallbacks``); the mesh
        state from just before it is carried over.
        """
        fallbacks = fallbacks or {}
        records: list[StepRecord] = []
        pending = list(steps)
        while pending:
            try:
                result = self.call(worker.run_steps, state, pending)
            except ChildError as exc:
                # the child died during the first pending step: skip it
                records.append(StepRecord(pending[0][0], 0.0, False, {}, str(exc)))
                failed_name = pending[0][0]
                pending = pending[1:]
                if failed_name in fallbacks:
                    pending.insert(0, fallbacks.pop(failed_name))
                continue
            state = result.state
            records.extend(result.records)
            if result.failed_at is None:
                break
            self.recycle()
            failed_name = pending[result.failed_at][0]
            pending = pending[result.failed_at + 1:]
            if failed_name in fallbacks:
                pending.insert(0, fallbacks.pop(failed_name))
        return state, records
