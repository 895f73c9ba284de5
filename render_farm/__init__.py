"""The render farm: one job over many processes, GPUs and machines, every frame exactly once.

- :mod:`render_farm.job` - the coordinator (claim, plan, dispatch, retry, quarantine, finalise
  from disk) and :class:`~render_farm.job.Progress` for progress callbacks.
- :mod:`render_farm.executors` - the :class:`~render_farm.executors.Executor` interface, the
  local process pool and Ray actors.
- :mod:`render_farm.worker` - what every worker runs (a warm renderer, batches of frames).
- :mod:`render_farm.ledger` - the SQLite (WAL) job ledger in the output folder (a sweep's
  folder for all its variants: a sweep is one job); its schema is documented there for other
  readers (``synth status``, the service).
- :mod:`render_farm.status` - ``synth status DIR``.
- :mod:`render_farm.reaper` - ends a killed coordinator's processes.
"""
