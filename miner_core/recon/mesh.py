"""From a fitted field to a mesh: density on a lattice, a solid at an opacity level (holes filled, optional
largest component), marching cubes (scikit-image), the level chosen by how well the mesh's silhouettes
match the masks."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import trimesh
from numpy.typing import NDArray
from scipy.ndimage import binary_fill_holes, label
from skimage.measure import marching_cubes

from miner_core.geometry.cameras import Camera
from miner_core.geometry.voxels import VoxelGrid
from miner_core.metrics.cameras import silhouette_iou
from miner_core.recon.fields import OccupancyField
from miner_core.render.rasterize import rasterize

ALPHA_LEVELS = (0.05, 0.1, 0.2, 0.35, 0.5, 0.7)


@dataclass(frozen=True)
class FieldMesh:
    """The extracted mesh, the solid voxel grid it was meshed from, the per-voxel opacity level used, and
    each view's silhouette IoU at that level."""

    mesh: trimesh.Trimesh
    grid: VoxelGrid
    level: float
    ious: NDArray[np.float64]


@torch.no_grad()
def density_lattice(field: OccupancyField, resolution: int) -> tuple[NDArray[np.float64], float]:
    """(R, R, R) densities at voxel centres over the field's cube, indexed [x, y, z]; and the voxel size."""
    B = field.bound
    voxel = 2 * B / resolution
    ax = torch.linspace(-B + voxel / 2, B - voxel / 2, resolution)
    gx, gy, gz = torch.meshgrid(ax, ax, ax, indexing="ij")
    pts = torch.stack([gx, gy, gz], dim=-1).reshape(-1, 3)
    out = torch.cat([field(chunk) for chunk in pts.split(1 << 17)])
    return out.reshape(resolution, resolution, resolution).double().numpy(), voxel


def lattice_mesh(alpha: NDArray[np.float64], level: float, bound: float, voxel: float) -> trimesh.Trimesh | None:
    """Marching cubes of the opacity lattice at ``level`` (None when nothing crosses it)."""
    vol = np.pad(alpha, 1)
    if not (vol.max() > level > vol.min()):
        return None
    verts, faces, _, _ = marching_cubes(vol, level=level, spacing=(voxel,) * 3)
    verts = verts - bound - voxel / 2  # padding shift: index 1 is the first voxel centre
    return trimesh.Trimesh(vertices=verts, faces=faces[:, ::-1], process=True)


def seen_fraction(bound: float, resolution: int, cameras: Sequence[Camera]) -> NDArray[np.float64]:
    """(R, R, R) share of the cameras in whose image each voxel centre lies (indexed [x, y, z])."""
    voxel = 2 * bound / resolution
    ax = np.linspace(-bound + voxel / 2, bound - voxel / 2, resolution)
    pts = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    seen = np.zeros(len(pts))
    for c in cameras:
        p = c.project(pts)
        seen += (
            (p.depth > 0)
            & (p.uv[:, 0] > -0.5)
            & (p.uv[:, 0] < c.width - 0.5)
            & (p.uv[:, 1] > -0.5)
            & (p.uv[:, 1] < c.height - 0.5)
        )
    return (seen / len(cameras)).reshape(resolution, resolution, resolution)


def solid_at(alpha: NDArray[np.float64], level: float, largest_component: bool) -> NDArray[np.bool_]:
    """Voxels with opacity >= level, interior holes filled (a silhouette-trained density may be hollow),
    optionally only the largest 26-connected component."""
    occ = binary_fill_holes(alpha >= level)
    if largest_component and occ.any():
        lab, n = label(occ, structure=np.ones((3, 3, 3)))
        if n > 1:
            occ = lab == (np.argmax(np.bincount(lab.ravel())[1:]) + 1)
    return np.asarray(occ, dtype=bool)


def extract_mesh(
    field: OccupancyField,
    masks: Sequence[NDArray[np.bool_]],
    cameras: Sequence[Camera],
    resolution: int = 96,
    levels: Sequence[float] = ALPHA_LEVELS,
    largest_component: bool = True,
    min_seen: float = 0.5,
) -> FieldMesh:
    """Mesh the field. The density becomes a per-voxel opacity ``1 - exp(-sigma * voxel)``, zeroed where
    fewer than ``min_seen`` of the cameras see the voxel (silhouettes say nothing there, as in the visual
    hull). For each candidate level the solid (holes filled; with ``largest_component`` only the largest
    piece, so floaters go) is meshed by marching cubes; the level whose mesh silhouettes have the best
    mean IoU with the masks is kept."""
    sigma, voxel = density_lattice(field, resolution)
    alpha = 1.0 - np.exp(-sigma * voxel)
    alpha[seen_fraction(field.bound, resolution, cameras) < min_seen] = 0.0
    origin = np.full(3, -field.bound + voxel / 2)
    best: FieldMesh | None = None
    for level in levels:
        occ = solid_at(alpha, level, largest_component)
        if not occ.any():
            continue
        grid = VoxelGrid(occ, origin, voxel)
        try:
            m = grid.to_mesh()
        except ValueError:  # too thin at this level
            continue
        ious = np.array(
            [
                silhouette_iou(rasterize(np.asarray(m.vertices), np.asarray(m.faces), c).mask, mk)
                for mk, c in zip(masks, cameras, strict=True)
            ]
        )
        if best is None or ious.mean() > best.ious.mean():
            best = FieldMesh(m, grid, float(level), ious)
    if best is None:
        raise ValueError("the field is empty: no level produced a surface")
    return best
