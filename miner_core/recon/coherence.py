"""Silhouette-coherence pose selection: the silhouettes choose among the poses the keypoints allow.

Beyond the paper. A view with 3-4 keypoints has several level poses that fit them about equally well
(local minima of the keypoint cost over viewing directions,
:func:`~miner_core.geometry.upright.resection_costs`), and the lowest is often 30-70 degrees off (the
geometry bench's chair: 5 of 11 views). The silhouettes decide between them by silhouette coherence
(Hernandez, Schmitt & Cipolla, PAMI 2007): carve a voxel hull with every view's silhouette and measure
how much of each silhouette the hull's projection covers. With the right cameras the hull contains the
object and covers every silhouette; a wrong camera carves away part of the object that the other views
see, and their coverage drops. (Coverage, not IoU: IoU also rewards a wrong camera for trimming the hull's
excess, and on a test shape rated cameras orbited 10-20 degrees above the true ones.)

Coherence of a set of cameras (OpenCV, world-to-camera, pixel centres at integers): voxel centres on a
``resolution``^3 grid over the cube of half-side ``margin`` x the object radius
(:func:`~miner_core.recon.optimize.object_radius`) centred at the world origin, where the field's cube is
too; a voxel is kept when it projects inside every view's silhouette dilated by ``tolerance`` x the
median silhouette's bounding-box diagonal (at least 1 pixel; 3-4 pixels on the geometry bench) or outside
that image (the tolerance keeps thin parts alive under cameras a few degrees off). The kept
voxels are splatted into each view (each centre's pixel, dilated by half the voxel's projected size) and
the score is the mean over views of the fraction of the (undilated) silhouette the splat covers, in [0, 1].

:func:`select_poses` keeps, per view, the ``hypotheses`` lowest local minima of the keypoint cost at least
``separation_deg`` apart and climbs by steepest ascent: at each move, of every view's hypotheses the one
that raises the coherence most replaces its view's camera, until no hypothesis raises it by ``min_gain``.
(Cyclic coordinate ascent instead moved views that were right to make up for a wrong view not yet
replaced.)
The bundle adjustment then starts from both sets and keeps the lower converged loss
(:func:`~miner_core.recon.candidates.reconstruct_best`); :mod:`miner_core.recon.pose_search` chains the
two and alternates them.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera, rotation_angle_deg
from miner_core.geometry.init import PerspectiveInit
from miner_core.geometry.upright import estimate_up, resection_costs, sphere_directions
from miner_core.recon.optimize import object_radius

F64 = NDArray[np.float64]


_CROSS = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))


def _dilate_diamond(img: NDArray[np.uint8], r: int) -> NDArray[np.uint8]:
    """Dilation by the L1 ball of radius ``r`` (``scipy.ndimage.binary_dilation(iterations=r)``; radius 0
    leaves the image as it is): ``r`` dilations by the 3 x 3 cross, the same image as one by the diamond and
    at radius 138 on a ten-view stack 20 times faster (13 against 287 ms)."""
    return np.asarray(cv2.dilate(img, _CROSS, iterations=r)) if r > 0 else img.copy()


@dataclass(frozen=True)
class _View:
    keep: NDArray[np.bool_]  # (V,) voxel not carved by this view
    pix: NDArray[np.int32]  # (V,) flat pixel index of the voxel centre, -1 outside the image
    radius_px: int  # splat dilation


class SilhouetteCoherence:
    """Silhouette coherence of cameras against masks (see the module docstring).

    Args:
        masks: (H, W) bool silhouettes, one per camera, all of one size.
        cameras: the current camera of each view.
        resolution: voxels per side.
        margin: the cube's half-side in object radii.
        tolerance_px: dilation of the silhouettes used for carving, pixels (see :func:`carving_tolerance_px`).
        misses: the share of the other views (rounded down) that may put a voxel outside their silhouette
            before it is carved (0: every view carves, the hull of the module docstring; above 0 one
            occluded or cut mask does not carve what the rest see).
    """

    def __init__(
        self,
        masks: Sequence[NDArray[np.bool_]],
        cameras: Sequence[Camera],
        resolution: int = 48,
        margin: float = 1.3,
        tolerance_px: int = 3,
        misses: float = 0.0,
    ) -> None:
        if len(masks) != len(cameras):
            raise ValueError(f"{len(masks)} masks for {len(cameras)} cameras")
        self.allowed = int(np.floor(misses * (len(masks) - 1)))
        B = margin * object_radius(masks, cameras)
        ax = (np.arange(resolution) + 0.5) / resolution * 2 * B - B
        self.points: F64 = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
        self._points_t = np.ascontiguousarray(self.points.T)
        self.voxel = 2 * B / resolution
        self.masks = [np.asarray(m, dtype=bool) for m in masks]
        self.height, self.width = self.masks[0].shape
        self.tolerance_px = tolerance_px
        self._carving_flat = [(_dilate_diamond(m.astype(np.uint8), tolerance_px) > 0).reshape(-1) for m in self.masks]
        self._areas = [int(m.sum()) for m in self.masks]
        self._masks_u8 = [m.astype(np.uint8) for m in self.masks]
        self._areas_arr = np.array(self._areas, dtype=np.float64)
        self._stacks: dict[int, NDArray[np.uint8]] = {}
        self._full_radius = self.height + self.width - 2  # a splat this wide covers the whole image
        self.cameras = list(cameras)
        self._views = [self.project(k, c) for k, c in enumerate(self.cameras)]

    def project(self, k: int, cam: Camera) -> _View:
        """View ``k``'s carving and splatting data under ``cam`` (for :meth:`trial` and :meth:`set_camera`)."""
        x, y, z = cam.R @ self._points_t + cam.t[:, None]  # (3, V): rows contiguous
        front = z > 1e-9
        all_front = bool(front.all())
        zs = z if all_front else np.where(front, z, 1.0)
        u = np.rint(x / zs * cam.K[0, 0] + cam.K[0, 2])
        v = np.rint(y / zs * cam.K[1, 1] + cam.K[1, 2])
        # in the image: -0.5 <= u < W - 0.5 before rounding is 0 <= j < W after (and no int overflow)
        inimg = (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        if not all_front:
            inimg &= front
        pix = np.where(inimg, v * self.width + u, -1).astype(np.int32)
        keep = self._carving_flat[k][np.maximum(pix, 0)] | ~inimg
        # the median depth of the grid's centres: the grid is symmetric about the origin, so with every
        # centre in front it is the origin's depth t_z (up to rounding, which only matters at a tie of ceil)
        zm = float(cam.t[2]) if all_front else (float(np.median(z[front])) if front.any() else 0.0)
        foot = self.voxel * cam.K[0, 0] / zm if zm > 0 else 1.0
        half = foot / 2
        if all_front and abs(half - round(half)) < 1e-6:
            half = self.voxel * cam.K[0, 0] / float(np.median(z)) / 2
        # a camera whose median voxel depth is small against its focal (a wild hypothesis) can give a splat
        # radius of thousands of pixels; a diamond of radius H + W - 2 already covers the whole image from any
        # pixel in it, so the radius is capped there (:meth:`_cover` fills such a view's image without a dilation)
        radius = max(min(int(np.ceil(half)), self._full_radius), 1)
        return _View(keep=keep, pix=pix, radius_px=radius)

    def _cover(self, views: Sequence[_View], occupied: NDArray[np.intp]) -> F64:
        """(F,) fraction of each view's silhouette covered by the splat of the voxels ``occupied``.

        The views are splatted into one stack of images, each padded above and below by the largest splat
        radius so that a dilation stays within its own image, and dilated and counted at once (the same
        figures as one image at a time, in one call per splat radius, on that radius's views only). A view
        whose splat radius covers its whole image (:attr:`_full_radius`) is not dilated: its image is filled
        when any voxel falls in it (the same figure; a dilation by a kernel thousands of pixels wide took
        minutes)."""
        H, W = self.height, self.width
        radii = [0 if v.radius_px >= self._full_radius else v.radius_px for v in views]
        pad = max(radii)
        Hp = H + 2 * pad
        stack = np.zeros((len(views) * Hp, W), dtype=np.uint8)
        hit = [v.pix[occupied] for v in views]
        stack.reshape(-1)[np.concatenate([p[p >= 0] + (j * Hp + pad) * W for j, p in enumerate(hit)])] = 1
        if len(set(radii)) == 1:
            grown = _dilate_diamond(stack, radii[0])
        else:
            grown = np.empty_like(stack)
            blocks, out = stack.reshape(len(views), Hp, W), grown.reshape(len(views), Hp, W)
            for r in set(radii):  # each radius dilates only its own views' images (each padded by pad >= r)
                idx = [j for j, rj in enumerate(radii) if rj == r]
                out[idx] = _dilate_diamond(blocks[idx].reshape(-1, W), r).reshape(len(idx), Hp, W)
        for j, v in enumerate(views):
            if v.radius_px >= self._full_radius:
                grown[j * Hp + pad : j * Hp + pad + H] = 1 if bool((hit[j] >= 0).any()) else 0
        covered = np.count_nonzero(cv2.bitwise_and(grown, self._mask_stack(pad)).reshape(len(views), -1), axis=1)
        return covered / np.maximum(self._areas_arr, 1)

    def _mask_stack(self, pad: int) -> NDArray[np.uint8]:
        """The masks as one stack of images padded by ``pad`` rows above and below (cached per pad)."""
        if pad not in self._stacks:
            self._stacks[pad] = np.concatenate([np.pad(m, ((pad, pad), (0, 0))) for m in self._masks_u8])
        return self._stacks[pad]

    def _carved(self, keeps: Sequence[NDArray[np.bool_]]) -> NDArray[np.int16]:
        """(V,) how many of the views whose ``keeps`` are given carve each voxel."""
        carved = np.zeros(len(self.points), dtype=np.int16)
        for keep in keeps:
            carved += ~keep
        return carved

    def _kept(self, keeps: Sequence[NDArray[np.bool_]]) -> NDArray[np.bool_]:
        """(V,) voxels carved by at most :attr:`allowed` of the views whose ``keeps`` are given."""
        if self.allowed == 0:
            return np.logical_and.reduce(keeps) if keeps else np.ones(len(self.points), dtype=bool)
        return np.asarray(self._carved(keeps) <= self.allowed)

    def _score(self, views: Sequence[_View]) -> F64:
        return self._cover(views, np.flatnonzero(self._kept([v.keep for v in views])))

    def view_scores(self) -> F64:
        """(F,) fraction of each view's silhouette covered by the hull's splat."""
        return self._score(self._views)

    def score(self) -> float:
        """Mean of :meth:`view_scores`."""
        return float(self.view_scores().mean())

    def trial(self, k: int, cam: Camera, view: _View | None = None) -> tuple[float, _View]:
        """The score with view ``k``'s camera replaced by ``cam`` (not committed), and that view's data
        (``view``, from :meth:`project`, saves the projection)."""
        v = view if view is not None else self.project(k, cam)
        return self.trials(k, [v])[0], v

    def trials(self, k: int, views: Sequence[_View]) -> list[float]:
        """The score with view ``k``'s data replaced by each of ``views`` (from :meth:`project`), not
        committed: :meth:`trial` of each, sharing the carving by the other views."""
        others = [v.keep for j, v in enumerate(self._views) if j != k]
        trial = list(self._views)
        out = []
        if self.allowed == 0:
            rest = self._kept(others)
            kept = (rest & v.keep for v in views)
        else:
            carved = self._carved(others)
            kept = (carved + ~v.keep <= self.allowed for v in views)
        for v, occupied in zip(views, kept, strict=True):
            trial[k] = v
            out.append(float(self._cover(trial, np.flatnonzero(occupied)).mean()))
        return out

    def set_camera(self, k: int, cam: Camera, view: _View | None = None) -> None:
        """Commit ``cam`` as view ``k``'s camera (``view`` from :meth:`trial` saves a projection)."""
        self.cameras[k] = cam
        self._views[k] = view if view is not None else self.project(k, cam)

    def climb(
        self, hypotheses: Sequence[Sequence[tuple[Camera, _View]]], score: float, max_moves: int, min_gain: float
    ) -> float:
        """Steepest ascent over each view's ``hypotheses`` (cameras with their :meth:`project` data): at each
        move, of every view's hypotheses the one that raises the score most replaces its view's camera, until
        none raises it by ``min_gain`` or ``max_moves`` were made. ``score`` is the current :meth:`score`;
        returns the score reached."""
        for _ in range(max_moves):
            best: tuple[float, int, Camera, _View] | None = None
            for k, hyps in enumerate(hypotheses):
                for (cam, view), s in zip(hyps, self.trials(k, [v for _, v in hyps]), strict=True):
                    if s > score + min_gain and (best is None or s > best[0]):
                        best = (s, k, cam, view)
            if best is None:
                break
            score = best[0]
            self.set_camera(best[1], best[2], best[3])
        return score


def carving_tolerance_px(masks: Sequence[NDArray[np.bool_]], tolerance: float) -> int:
    """``tolerance`` x the median bounding-box diagonal of the silhouettes, rounded, at least 1 pixel."""
    diag = []
    for m in masks:
        ys, xs = np.nonzero(m)
        if len(xs):
            diag.append(np.hypot(xs.max() - xs.min() + 1, ys.max() - ys.min() + 1))
    return max(round(tolerance * float(np.median(diag))), 1) if diag else 1


def separated_minima(directions: F64, cost: F64, n: int, separation_deg: float) -> list[int]:
    """Indices of the ``n`` lowest finite costs whose directions (D, 3) are pairwise at least
    ``separation_deg`` apart (greedy non-maximum suppression, lowest cost first)."""
    cos_sep = np.cos(np.radians(separation_deg))
    chosen: list[int] = []
    for i in np.argsort(cost):
        if not np.isfinite(cost[i]) or len(chosen) >= n:
            break
        if not chosen or float(np.max(directions[chosen] @ directions[i])) < cos_sep:
            chosen.append(int(i))
    return chosen


@dataclass(frozen=True)
class PoseSelection:
    """Cameras after silhouette-coherence selection.

    Attributes:
        cameras: one per view (those not in ``changed`` are the starting cameras).
        changed: views whose rotation moved by more than 1 degree from the starting camera.
        coherence_before, coherence_after: the cluster's silhouette coherence, in [0, 1].
        hypotheses: (F,) hypotheses tried per view.
        seconds: wall time.
    """

    cameras: list[Camera]
    changed: list[int]
    coherence_before: float
    coherence_after: float
    hypotheses: list[int]
    seconds: float


def select_poses(
    masks: Sequence[NDArray[np.bool_]],
    init: PerspectiveInit,
    W: F64,
    inliers: NDArray[np.bool_],
    hypotheses: int = 20,
    separation_deg: float = 10.0,
    max_moves: int | None = None,
    directions: int = 1500,
    resolution: int = 48,
    tolerance: float = 0.03,
    loss_scale_px: float = 2.0,
    min_gain: float = 1e-3,
    start: Sequence[Camera] | None = None,
    misses: float = 0.0,
) -> PoseSelection:
    """Choose each view's level camera among its keypoint hypotheses by silhouette coherence (see the
    module docstring).

    Args:
        masks: (H, W) silhouettes, one per camera of ``init``.
        init: level cameras and points (``prior="upright"``), world frame of the factorization.
        W: (2F, P) keypoints in pixels; ``inliers`` (F, P) the entries the factorization kept.
        hypotheses: keypoint-cost minima kept per view; ``separation_deg`` their least separation.
        max_moves: camera replacements at most (default twice the views).
        directions: viewing directions of the keypoint-cost grid.
        resolution: coherence grid (voxels per side).
        tolerance: carving tolerance, a fraction of the silhouettes' size (:func:`carving_tolerance_px`).
        min_gain: the least rise of the coherence that moves a view (below it, voxelisation noise).
        start: the cameras the ascent starts from (default ``init``'s), e.g. bundle-adjusted ones in the
            frame of ``init``; the hypotheses still come from ``init``'s points and up direction.
        misses: the coherence's carving tolerance in views (:class:`SilhouetteCoherence`).
    """
    t0 = time.perf_counter()
    R0 = np.stack([c.R for c in init.cameras])
    u = estimate_up(R0)
    if np.max(np.abs(R0[:, 0, :] @ u)) > 1e-6:
        raise ValueError("select_poses needs level cameras (initialise them with prior='upright')")
    tol = carving_tolerance_px(masks, tolerance)
    base = list(start) if start is not None else list(init.cameras)
    coh = SilhouetteCoherence(masks, base, resolution=resolution, tolerance_px=tol, misses=misses)
    before = coh.score()
    grid = sphere_directions(directions)
    obs_all = W.reshape(-1, 2, W.shape[1]).transpose(0, 2, 1)  # (F, P, 2)
    hyps: list[list[tuple[Camera, _View]]] = []
    for k, c in enumerate(init.cameras):
        sel = inliers[k]
        if sel.sum() < 3:
            hyps.append([])
            continue
        Rs, T, cost, dirs = resection_costs(init.points[sel], obs_all[k][sel], u, c.K, grid, loss_scale_px)
        cams = [
            Camera(R=Rs[i], t=T[i], K=c.K, width=c.width, height=c.height)
            for i in separated_minima(dirs, cost, hypotheses, separation_deg)
        ]
        hyps.append([(h, coh.project(k, h)) for h in cams])  # projected once, tried at every move
    coh.climb(hyps, before, max_moves if max_moves is not None else 2 * len(init.cameras), min_gain)
    changed = [k for k, (a, b) in enumerate(zip(coh.cameras, base, strict=True)) if rotation_angle_deg(a.R, b.R) > 1.0]
    return PoseSelection(
        cameras=list(coh.cameras),
        changed=changed,
        coherence_before=before,
        coherence_after=coh.score(),
        hypotheses=[len(h) for h in hyps],
        seconds=time.perf_counter() - t0,
    )
