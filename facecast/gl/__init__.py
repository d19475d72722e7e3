"""Off-screen OpenGL (moderngl over EGL), shared by the studio and the renderer.

Draw with ``from facecast.gl.render import Light, render``.
"""

from .context import get_context, renderer_name
from .render import Light, Renderer, RenderResult, default_renderer

__all__ = ["Light", "RenderResult", "Renderer", "default_renderer", "get_context", "renderer_name"]
