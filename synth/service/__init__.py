"""The rendering service: ``synth serve`` (FastAPI + uvicorn), its job store and status page.

See ``synth/service/README.md``. Jobs run as ``synth generate`` child processes, one process
group each, and their progress is read from what is on disk (a frame is complete once its
``_meta.json`` exists), so the server can be killed and restarted without losing a job.
"""
