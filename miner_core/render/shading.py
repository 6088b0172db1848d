"""Shading helpers over :func:`~miner_core.render.rasterize.rasterize` (pictures of meshes)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera
from miner_core.render.rasterize import Raster, rasterize


def face_normals(vertices: NDArray[np.float64], faces: NDArray[np.int64]) -> NDArray[np.float64]:
    """(F, 3) unit face normals (right-hand rule on the vertex order); zero for degenerate faces."""
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def lambert(
    raster: Raster,
    normals: NDArray[np.float64],
    camera: Camera,
    light_dir: NDArray[np.float64],
    ambient: float = 0.3,
) -> NDArray[np.float64]:
    """(H, W) Lambertian intensity in [0, 1] for the visible faces, zero elsewhere.

    Normals are flipped to face the camera (two-sided surfaces); ``light_dir`` is the world direction
    *towards* the light, unit length.
    """
    hit = raster.face >= 0
    out = np.zeros(raster.face.shape)
    n = normals[raster.face[hit]]
    view = camera.R[2]  # camera forward axis in world coordinates
    n = np.where((n @ view)[:, None] > 0, -n, n)
    out[hit] = ambient + (1.0 - ambient) * np.clip(n @ light_dir, 0.0, 1.0)
    return out


def render_gray(
    vertices: NDArray[np.float64], faces: NDArray[np.int64], camera: Camera, background: float = 1.0
) -> NDArray[np.uint8]:
    """(H, W, 3) uint8 picture of a mesh in flat grey, lit from the camera's upper left."""
    raster = rasterize(vertices, faces, camera)
    light = camera.R.T @ np.array([-0.4, -0.6, -0.7])
    light /= np.linalg.norm(light)
    shade = lambert(raster, face_normals(vertices, faces), camera, light)
    img = np.where(raster.mask, 0.15 + 0.8 * shade, background)
    return np.repeat((np.clip(img, 0, 1) * 255).round().astype(np.uint8)[..., None], 3, axis=2)


def silhouette(vertices: NDArray[np.float64], faces: NDArray[np.int64], camera: Camera) -> NDArray[np.bool_]:
    """(H, W) boolean silhouette of a mesh."""
    return rasterize(vertices, faces, camera).mask
