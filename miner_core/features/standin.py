"""A weights-free stand-in backbone: shape descriptors computed inside the silhouette.

Where no pretrained ViT weights exist (as on the offline development machines) the pipeline still has to
run end to end. This backbone reads only the foreground silhouette of each (masked) input, so it is
invariant to texture and background by construction, and describes it with classical shape statistics.
Its quality is measured by the features benchmark beside the oracle figures; it is not DINO.

Input convention (the :class:`~miner_core.features.backbones.Backbone` protocol): images (B, 3, H, W),
ImageNet-normalised, masked so that background pixels hold the ImageNet mean, i.e. exactly 0 after
normalisation (:func:`miner_core.features.preprocess.to_tensor`). The silhouette is ``any(x != 0)``
over channels. Unmasked inputs give a silhouette of (almost) the whole frame: this backbone needs masks.

Global descriptor (``cls_features``, D = 128), each block L2-normalised then weighted:
  - thickness: histogram (16 bins) of the distance transform over foreground pixels, in units of
    sqrt(area) -- how thin the parts are (legs, slats) is stable across viewpoints;
  - radial: histogram (16 bins) of the distance of foreground pixels from the centroid, / sqrt(area);
  - layout: the silhouette's bounding box resampled to 8 x 8 occupancy (64);
  - contour orientation: histogram (16 bins) of silhouette-edge gradient orientations, magnitude-weighted;
  - moments: log-scaled Hu moments (7), bbox aspect, extent, solidity, eccentricity (4), padded to 16.

Dense features (``dense_features``, C = 8 per patch cell): centroid-relative position in units of the
silhouette's RMS radius (2), normalised distance transform (1), foreground fraction of the cell (1) and
the cell's mean edge-orientation vector (cos 2θ, sin 2θ) and magnitude (3), plus a constant (1) so that a
background cell is not the zero vector. Saliency is the cell's foreground fraction.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.features.grid import cell_centres, cell_means, grid_shape

LAYOUT = 8
DESCRIPTOR_DIM = 64 + LAYOUT * LAYOUT
_BLOCK_WEIGHTS = {"thickness": 1.0, "radial": 1.0, "layout": 1.0, "orientation": 0.7, "moments": 0.7}


def silhouettes(x: torch.Tensor) -> NDArray[np.bool_]:
    """(B, 3, H, W) masked, normalised images -> (B, H, W) bool foreground."""
    return np.asarray((x.detach() != 0).any(dim=1).cpu().numpy())


def _hist(values: NDArray[np.float64], bins: int, hi: float, weights: NDArray[np.float64] | None = None) -> NDArray:
    h, _ = np.histogram(np.clip(values, 0, hi - 1e-9), bins=bins, range=(0.0, hi), weights=weights)
    return h.astype(np.float64)


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = float(np.linalg.norm(v))
    return v / n if n > 0 else v


def silhouette_descriptor(mask: NDArray[np.bool_]) -> NDArray[np.float64]:
    """(H, W) bool silhouette -> (128,) descriptor (see module docstring); zeros for an empty mask."""
    out = np.zeros(DESCRIPTOR_DIM)
    m8 = mask.astype(np.uint8)
    area = float(m8.sum())
    if area < 4:
        return out
    s = np.sqrt(area)
    dt = cv2.distanceTransform(np.pad(m8, 1), cv2.DIST_L2, 5)[1:-1, 1:-1]
    ys, xs = np.nonzero(mask)
    thick = _hist(dt[ys, xs] / s, 16, 0.4)
    cy, cx = ys.mean(), xs.mean()
    radial = _hist(np.hypot(ys - cy, xs - cx) / s, 16, 1.6)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    crop = m8[y0:y1, x0:x1].astype(np.float32)
    layout = cv2.resize(crop, (LAYOUT, LAYOUT), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
    gx = cv2.Sobel(m8.astype(np.float32), cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(m8.astype(np.float32), cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    sel = mag > 0
    theta = np.mod(np.arctan2(gy[sel], gx[sel]), np.pi)  # edge orientation, sign-free
    orient = _hist(theta.astype(np.float64), 16, np.pi, weights=mag[sel].astype(np.float64))
    hu = cv2.HuMoments(cv2.moments(m8, binaryImage=True)).ravel()
    hu = -np.sign(hu) * np.log10(np.abs(hu) + 1e-30) / 30.0
    contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    hull_area = float(cv2.contourArea(cv2.convexHull(np.concatenate(contours)))) if contours else area
    cov = np.cov(np.stack([xs, ys]).astype(np.float64))
    ev = np.sort(np.linalg.eigvalsh(cov))
    shape = np.array(
        [
            (x1 - x0) / max(y1 - y0, 1) / 2.0,
            area / ((x1 - x0) * (y1 - y0)),
            area / max(hull_area, 1.0),
            1.0 - np.sqrt(max(ev[0], 0.0) / max(ev[1], 1e-9)),
        ]
    )
    moments = np.concatenate([hu, shape, np.zeros(5)])
    blocks = {"thickness": thick, "radial": radial, "layout": layout, "orientation": orient, "moments": moments}
    return np.concatenate([_BLOCK_WEIGHTS[k] * _unit(v) for k, v in blocks.items()])


def dense_descriptor(mask: NDArray[np.bool_], patch: int, stride: int) -> NDArray[np.float64]:
    """(H, W) bool silhouette -> (h, w, 8) per-cell features on the patch grid (see module docstring)."""
    h, w = grid_shape(mask.shape[0], mask.shape[1], patch, stride)
    m8 = mask.astype(np.uint8)
    out = np.zeros((h, w, 8))
    out[..., 7] = 1.0
    area = float(m8.sum())
    if area < 4:
        return out
    ys, xs = np.nonzero(mask)
    cy, cx = ys.mean(), xs.mean()
    rms = float(np.sqrt(((ys - cy) ** 2 + (xs - cx) ** 2).mean())) + 1e-9
    dt = cv2.distanceTransform(np.pad(m8, 1), cv2.DIST_L2, 5)[1:-1, 1:-1] / np.sqrt(area)
    gx = cv2.Sobel(m8.astype(np.float32), cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(m8.astype(np.float32), cv2.CV_32F, 0, 1, ksize=3)
    ang = 2.0 * np.arctan2(gy, gx)
    mag = np.hypot(gx, gy)
    c2, s2 = mag * np.cos(ang), mag * np.sin(ang)

    def pool(a: NDArray) -> NDArray[np.float64]:
        return cell_means(a, patch, stride)

    centres_y = cell_centres(np.arange(h), patch, stride)
    centres_x = cell_centres(np.arange(w), patch, stride)
    out[..., 0] = ((centres_x[None, :] - cx) / rms) * np.ones((h, 1))
    out[..., 1] = ((centres_y[:, None] - cy) / rms) * np.ones((1, w))
    out[..., 2] = pool(dt) * 4.0
    out[..., 3] = pool(m8.astype(np.float64))
    mm = pool(mag) + 1e-9
    out[..., 4] = pool(c2) / mm
    out[..., 5] = pool(s2) / mm
    out[..., 6] = np.minimum(pool(mag) / 2.0, 1.0)
    return out


class SilhouetteBackbone:
    """The weights-free stand-in (registry name ``silhouette``); see the module docstring.

    Args:
        patch_size: side of a dense-feature cell in pixels (the ViT patch it stands in for).
        image_size: the input size the preprocessing resizes to.
    """

    def __init__(self, patch_size: int = 8, image_size: int = 224) -> None:
        self._patch = patch_size
        self._size = image_size
        self.embed_dim = DESCRIPTOR_DIM

    @property
    def name(self) -> str:
        return "silhouette"

    @property
    def patch_size(self) -> int:
        return self._patch

    @property
    def image_size(self) -> int:
        return self._size

    def _check(self, x: torch.Tensor, stride: int) -> None:
        if x.ndim != 4 or x.shape[1] != 3:
            raise InputError("images", f"expected a (B, 3, H, W) batch, got shape {tuple(x.shape)}")
        if self.patch_size % stride:
            raise InputError("stride", f"{stride} does not divide the patch size {self.patch_size}")
        if (x.shape[2] - self.patch_size) % stride or (x.shape[3] - self.patch_size) % stride:
            raise InputError(
                "image size", f"{tuple(x.shape[2:])} does not fit patch {self.patch_size} / stride {stride}"
            )

    def cls_features(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) -> (B, 128) silhouette descriptors (float32)."""
        self._check(x, self.patch_size)
        d = np.stack([silhouette_descriptor(m) for m in silhouettes(x)])
        return torch.from_numpy(d).float()

    def dense_features(
        self, x: torch.Tensor, layer: int = -1, facet: str = "key", stride: int | None = None
    ) -> torch.Tensor:
        """(B, 3, H, W) -> (B, h, w, 8) per-cell features; ``layer`` and ``facet`` have no meaning here."""
        s = stride or self.patch_size
        self._check(x, s)
        d = np.stack([dense_descriptor(m, self.patch_size, s) for m in silhouettes(x)])
        return torch.from_numpy(d).float()

    def cls_saliency(self, x: torch.Tensor, stride: int | None = None) -> torch.Tensor:
        """(B, 3, H, W) -> (B, h, w) foreground fraction of each cell, in [0, 1]."""
        return self.dense_features(x, stride=stride)[..., 3]
