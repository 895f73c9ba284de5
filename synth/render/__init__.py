"""Renderers behind one interface (:mod:`synth.render.base`)."""

from synth.render.base import BACKENDS, RenderOutput, Renderer, create_renderer

__all__ = ["BACKENDS", "RenderOutput", "Renderer", "create_renderer"]
