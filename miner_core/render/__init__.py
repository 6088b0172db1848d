"""CPU rendering: a vectorised z-buffer rasteriser and simple shading (no OpenGL needed)."""

from miner_core.render.rasterize import Raster, rasterize
from miner_core.render.shading import render_gray, silhouette

__all__ = ["Raster", "rasterize", "render_gray", "silhouette"]
