"""A voxel occupancy grid on a regular lattice in the world frame, and its marching-cubes surface.

The visual hull (:mod:`miner_core.evaluation.oracle`) carves one; mesh extraction from an occupancy field
(:mod:`miner_core.recon.mesh`) samples one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.ndimage import gaussian_filter
from skimage.measure import marching_cubes


@dataclass(frozen=True)
class VoxelGrid:
    """Occupancy (R, R, R) bool indexed [x, y, z]; voxel centre ``origin + (i, j, k) * voxel``."""

    occupancy: NDArray[np.bool_]
    origin: NDArray[np.float64]
    voxel: float

    def centers(self) -> NDArray[np.float64]:
        """(R^3, 3) world coordinates of the voxel centres, in occupancy.ravel() order."""
        r = self.occupancy.shape[0]
        ax = self.origin[0] + np.arange(r) * self.voxel
        g = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1)
        return g.reshape(-1, 3)

    def to_mesh(self, smooth: float = 0.6) -> trimesh.Trimesh:
        """Marching-cubes surface of the occupancy (zero-padded, Gaussian ``smooth`` in voxels)."""
        if not self.occupancy.any():
            raise ValueError("empty occupancy: nothing to mesh")
        vol = np.pad(self.occupancy.astype(np.float64), 2)
        if smooth > 0:
            vol = gaussian_filter(vol, smooth)
        if vol.max() <= 0.5:
            raise ValueError("occupancy too thin to mesh")
        verts, faces, _, _ = marching_cubes(vol, level=0.5, spacing=(self.voxel,) * 3)
        verts = verts + self.origin - 2 * self.voxel
        return trimesh.Trimesh(vertices=verts, faces=faces[:, ::-1], process=True)
