"""Independent checks of a synthetic world: do the declared cameras re-project the meshes onto the masks?

The silhouette here is found by casting a ray through every pixel centre with trimesh's ray-triangle
intersector (camera centre ``-R^T t``, direction ``R^T K^-1 [u, v, 1]``), not with the world's own
rasteriser, so a wrong camera convention in either shows up as a low IoU.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.metrics.cameras import silhouette_iou
from miner_core.synthetic.scene import Scene


def raycast_silhouette(mesh: trimesh.Trimesh, cam: Camera) -> NDArray[np.bool_]:
    """(H, W) silhouette: True where the ray through the pixel centre ``(u, v) = (col, row)`` hits ``mesh``.

    Only pixels inside the (one-pixel dilated) bounding box of the projected vertices are cast.
    """
    out = np.zeros((cam.height, cam.width), bool)
    uv = cam.project(np.asarray(mesh.vertices)).uv
    j0, i0 = np.maximum(np.floor(uv.min(0)).astype(int) - 1, 0)
    j1 = min(int(np.ceil(uv[:, 0].max())) + 1, cam.width - 1)
    i1 = min(int(np.ceil(uv[:, 1].max())) + 1, cam.height - 1)
    if j1 < j0 or i1 < i0:
        return out
    jj, ii = np.meshgrid(np.arange(j0, j1 + 1), np.arange(i0, i1 + 1))
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)], axis=1).astype(np.float64)
    dirs = pix @ np.linalg.inv(cam.K).T @ cam.R  # rows: R^T K^-1 [u, v, 1]
    origins = np.repeat(cam.center[None], len(dirs), axis=0)
    out[ii.ravel(), jj.ravel()] = mesh.ray.intersects_any(origins, dirs)
    return out


@dataclass(frozen=True)
class ReprojectionCheck:
    """IoU between each object image's mask and its mesh re-projected by its declared camera."""

    files: list[str]
    ious: NDArray[np.float64]

    @property
    def median(self) -> float:
        return float(np.median(self.ious))

    @property
    def minimum(self) -> float:
        return float(np.min(self.ious))


def reprojection_check(scene: Scene, max_occlusion: float = 0.0) -> ReprojectionCheck:
    """Re-project every instance mesh into its images (skipping images occluded more than
    ``max_occlusion``) and compare with the stored masks."""
    meshes = {inst.id: load_mesh(scene.path(inst.mesh)) for inst in scene.truth.instances}
    files, ious = [], []
    for im in scene.truth.images:
        if im.instance is None or im.occluded_fraction > max_occlusion:
            continue
        m = meshes[im.instance]
        sil = raycast_silhouette(m, scene.camera(im))
        files.append(im.file)
        ious.append(silhouette_iou(sil, read_mask(scene.path(im.mask))))
    return ReprojectionCheck(files, np.asarray(ious))
