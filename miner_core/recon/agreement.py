"""Do a cluster's views agree on one shape? Each view's mask against the hull of the others.

Beyond the paper (issue 16): the reprojection loss is a mean over every pixel, so a loose shape can fit the
silhouettes of a cluster that mixes two objects, or whose cameras are wrong, at a low loss. Here every view
``k`` is held out in turn; the other views carve a visual hull with their cameras (a voxel survives unless
more than ``misses`` of the views that see it put it outside their mask, so one occluded or ragged mask does
not carve the rest), and the hull is projected into view ``k``. The share of view ``k``'s mask that this
projection does not cover, ``unexplained[k]``, is near 0 when the views show one shape under correct
cameras (the hull of the others always contains the object, whose silhouette covers the mask), and large
when view ``k`` shows another object or sits at a wrong pose. Rays leaving through the image border carve
nothing (a voxel outside an image is not evidence of background), as in the oracle hull.

Frames: cameras are OpenCV world-to-camera with pixel centres at integers; masks are (H, W) bool in the
cameras' pixel frame; the grid spans ``[-bound, bound]^3`` in the world frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera

DISAGREE_AT = 0.2
"""A view disagrees when more than this share of its mask is unexplained by the hull of the others."""


@dataclass(frozen=True)
class ViewAgreement:
    """Result of :func:`view_agreement`.

    Attributes:
        unexplained: (F,) share of each view's mask outside the projected hull of the other views, in [0, 1].
        disagree_at: the share above which a view counts as disagreeing.
    """

    unexplained: NDArray[np.float64]
    disagree_at: float = DISAGREE_AT

    @property
    def disagreeing(self) -> NDArray[np.bool_]:
        """(F,) whether each view disagrees with the others."""
        return np.asarray(self.unexplained > self.disagree_at)

    @property
    def fraction_disagreeing(self) -> float:
        """Share of the views that disagree."""
        return float(self.disagreeing.mean())

    @property
    def median_unexplained(self) -> float:
        return float(np.median(self.unexplained))


def _voxel_centres(bound: float, resolution: int) -> tuple[NDArray[np.float64], float]:
    voxel = 2 * bound / resolution
    ax = np.linspace(-bound + voxel / 2, bound - voxel / 2, resolution)
    return np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3), voxel


def _footprint(points: NDArray[np.float64], cam: Camera, voxel: float) -> NDArray[np.bool_]:
    """(H, W) pixels covered by voxels of side ``voxel`` centred at ``points`` (N, 3): each centre splatted to
    its pixel, the gaps between splats closed (a morphological closing by the largest projected half-diagonal,
    which fills holes without growing the outline)."""
    cover = np.zeros((cam.height, cam.width), np.uint8)
    if len(points) == 0:
        return cover.astype(bool)
    p = cam.project(points)
    front = p.depth > 1e-9
    uv, z = p.uv[front], p.depth[front]
    j, i = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (i >= 0) & (i < cam.height) & (j >= 0) & (j < cam.width)
    cover[i[ok], j[ok]] = 1
    if ok.any():
        f = float(max(cam.K[0, 0], cam.K[1, 1]))
        r = int(np.ceil(f * voxel * np.sqrt(3) / 2 / float(z[ok].min())))
        if r > 0:
            disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
            cover = np.asarray(cv2.morphologyEx(cover, cv2.MORPH_CLOSE, disc), dtype=np.uint8)
    return cover.astype(bool)


def view_agreement(
    masks: Sequence[NDArray[np.bool_]],
    cameras: Sequence[Camera],
    bound: float,
    resolution: int = 64,
    misses: float = 0.2,
    disagree_at: float = DISAGREE_AT,
) -> ViewAgreement:
    """Hold out each view, carve the hull of the others and measure how much of the held-out mask it leaves
    unexplained (module docstring). ``misses``: the share of the other views that may put a voxel outside
    their mask before it is carved (rounded down); a voxel is kept only where at least half of the other
    views see it. Needs at least 3 views."""
    if len(masks) != len(cameras):
        raise ValueError(f"need as many masks as cameras (got {len(masks)} and {len(cameras)})")
    if len(masks) < 3:
        raise ValueError(f"view agreement needs at least 3 views (got {len(masks)})")
    pts, voxel = _voxel_centres(bound, resolution)
    n = len(masks)
    carve = np.zeros((n, len(pts)), bool)
    seen = np.zeros((n, len(pts)), bool)
    for k, (mask, cam) in enumerate(zip(masks, cameras, strict=True)):
        if mask.shape != (cam.height, cam.width):
            raise ValueError(f"mask {k} of shape {mask.shape} does not match its camera {cam.height}x{cam.width}")
        p = cam.project(pts)
        j, i = np.round(p.uv[:, 0]), np.round(p.uv[:, 1])
        inside = (p.depth > 0) & (i >= 0) & (i < cam.height) & (j >= 0) & (j < cam.width)
        ii, jj = i[inside].astype(np.int64), j[inside].astype(np.int64)
        seen[k] = inside
        carve[k, inside] = ~mask[ii, jj]
    carved, seen_by = carve.sum(0), seen.sum(0)
    allowed = int(np.floor(misses * (n - 1)))
    unexplained = np.zeros(n)
    for k, (mask, cam) in enumerate(zip(masks, cameras, strict=True)):
        keep = (carved - carve[k] <= allowed) & (2 * (seen_by - seen[k]) >= n - 1)
        area = int(mask.sum())
        if area == 0:
            continue
        cover = _footprint(pts[keep], cam, voxel)
        unexplained[k] = float((mask & ~cover).sum()) / area
    return ViewAgreement(unexplained=unexplained, disagree_at=disagree_at)
