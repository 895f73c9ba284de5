"""Sampling: a spec, the asset library and a (scene, frame) index in, a ``FrameScene`` out
(placement, camera views, lights, background) - nothing about how it will be drawn."""
