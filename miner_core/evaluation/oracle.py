"""The silhouette-only ceiling: visual hull from ground-truth cameras and masks, scored per instance.

A voxel (centre on a regular grid over ``[-extent, extent]^3`` in the world frame) is kept when it
projects inside the mask in every view where it projects inside the image, and inside the image in at
least half of the views (views where it falls outside the image do not carve it, but a voxel that most
cameras never see is not evidence of an object). The hull surface is extracted by marching cubes (scikit-image) on the
occupancy, lightly smoothed. Every later reconstruction stage is measured against this ceiling.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera
from miner_core.geometry.voxels import VoxelGrid
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import ShapeMetrics, evaluate_shape
from miner_core.synthetic.scene import Scene


def visual_hull(
    masks: Sequence[NDArray[np.bool_]], cameras: Sequence[Camera], resolution: int = 96, extent: float = 0.6
) -> VoxelGrid:
    """Carve a ``resolution``^3 grid over ``[-extent, extent]^3`` with the silhouettes ``masks`` (H, W)
    seen by ``cameras`` (OpenCV, world-to-camera; pixel centres at integers)."""
    if len(masks) != len(cameras) or not masks:
        raise ValueError(f"need as many masks as cameras (got {len(masks)} and {len(cameras)})")
    voxel = 2 * extent / resolution
    origin = np.full(3, -extent + voxel / 2)
    grid = VoxelGrid(np.ones((resolution,) * 3, bool), origin, voxel)
    pts = grid.centers()
    keep = np.ones(len(pts), bool)
    seen = np.zeros(len(pts), np.int64)
    for mask, cam in zip(masks, cameras, strict=True):
        if mask.shape != (cam.height, cam.width):
            raise ValueError(f"mask of shape {mask.shape} does not match camera {cam.height}x{cam.width}")
        proj = cam.project(pts)
        j = np.round(proj.uv[:, 0]).astype(np.int64)
        i = np.round(proj.uv[:, 1]).astype(np.int64)
        inside = (proj.depth > 0) & (i >= 0) & (i < cam.height) & (j >= 0) & (j < cam.width)
        carve = inside.copy()
        carve[inside] = ~mask[i[inside], j[inside]]
        keep &= ~carve
        seen += inside
    keep &= 2 * seen >= len(cameras)
    return VoxelGrid(keep.reshape((resolution,) * 3), origin, voxel)


@dataclass(frozen=True)
class OracleInstance:
    """The oracle result of one instance: views used, the hull mesh and its metrics (no alignment)."""

    instance: int
    family: str
    n_views: int
    mesh: trimesh.Trimesh
    metrics: ShapeMetrics


def oracle_scene(
    scene: Scene,
    resolution: int = 96,
    n_points: int = 10_000,
    progress: Callable[[int, int], None] | None = None,
) -> list[OracleInstance]:
    """Visual hull of every instance of ``scene`` from its true cameras and masks, scored against its
    true mesh in the same (world) frame, so without alignment."""
    out = []
    insts = scene.truth.instances
    for n, inst in enumerate(insts):
        ims = scene.images_of(inst.id)
        if not ims:
            raise InputError(scene.root / "truth.json", f"instance {inst.id} has no images")
        masks = [read_mask(scene.path(im.mask)) for im in ims]
        hull = visual_hull(masks, [scene.camera(im) for im in ims], resolution=resolution)
        gt = load_mesh(scene.path(inst.mesh))
        mesh = hull.to_mesh()
        out.append(
            OracleInstance(
                inst.id, inst.family, len(ims), mesh, evaluate_shape(mesh, gt, align=False, n_points=n_points)
            )
        )
        if progress:
            progress(n + 1, len(insts))
    return out
