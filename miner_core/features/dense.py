"""Dense backbone features of a cluster's images, each image framed on its object.

With masks and ``object_crop``, each image enters the backbone as the square around its silhouette
(:func:`~miner_core.features.preprocess.object_box`, padded where it leaves the photo) resized to the model
size; otherwise as the centre crop of the shorter side. Masked pixels are exactly 0 after normalisation.
Features live on the (strided) patch grid of :mod:`miner_core.features.grid`, in model-input pixels;
:meth:`ObjectFeatures.to_original` maps a model-input point back to its photo's pixel frame (pixel centres
at integers in both). Shared by the co-part keypoints (:mod:`miner_core.features.copart`) and the dense
matches of ``benchmarks/profiles/dense_matches.py``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from numpy.typing import NDArray

from miner_core.features.backbones import Backbone
from miner_core.features.preprocess import box_to_original, crop_box, object_box, resize_crop, to_original, to_tensor


@dataclass(frozen=True)
class ObjectFeatures:
    """Dense features of F images.

    Attributes:
        features: (F, h, w, C) float32 descriptors on the grid (not normalised).
        saliency: (F, h, w) float32 CLS-attention saliency in [0, 1], or None when not asked for.
        masks: the (size, size) masks as they entered the backbone (None entries without masks).
        boxes: each image's object box ``(left, top, side)`` in its photo, or None (centre crops).
        shapes: each photo's (H, W).
        size, patch, stride: model input side, patch side and grid stride, in model-input pixels.
    """

    features: NDArray[np.float32]
    saliency: NDArray[np.float32] | None
    masks: list[NDArray[np.bool_] | None]
    boxes: list[tuple[int, int, int]] | None
    shapes: list[tuple[int, int]]
    size: int
    patch: int
    stride: int

    def to_original(self, i: int, uv: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 2) model-input (u, v) of image ``i`` -> (N, 2) pixels of its photo."""
        if self.boxes is not None:
            return box_to_original(uv, self.boxes[i], self.size)
        h, w = self.shapes[i]
        return to_original(uv, h, w, self.size)

    def cell_side(self, i: int) -> float:
        """The grid stride of image ``i`` in its photo's pixels."""
        side = self.boxes[i][2] if self.boxes is not None else min(self.shapes[i])
        return self.stride * side / self.size


@torch.inference_mode()
def object_features(
    images: Sequence[NDArray[np.uint8]],
    backbone: Backbone,
    masks: Sequence[NDArray[np.bool_]] | None,
    layer: int,
    facet: str,
    stride: int,
    object_crop: bool,
    crop_margin: float,
    saliency: bool = True,
    batch_size: int = 8,
) -> ObjectFeatures:
    """Dense features (and optionally saliency) of (H_i, W_i, 3) uint8 RGB ``images`` (module docstring);
    ``stride`` must fit the backbone's grid (:func:`~miner_core.features.copart.fitting_stride`)."""
    size, patch = backbone.image_size, backbone.patch_size
    boxes = [object_box(m, crop_margin) for m in masks] if masks is not None and object_crop else None
    if boxes is not None:
        assert masks is not None
        prepared = [crop_box(img, bx, size) for img, bx in zip(images, boxes, strict=True)]
        pmasks: list[NDArray[np.bool_] | None] = [
            crop_box(m, bx, size, nearest=True) for m, bx in zip(masks, boxes, strict=True)
        ]
    else:
        prepared = [resize_crop(img, size) for img in images]
        pmasks = [resize_crop(m, size, nearest=True) for m in masks] if masks is not None else [None] * len(images)
    feats, sals = [], []
    for b in range(0, len(prepared), batch_size):
        x = to_tensor(prepared[b : b + batch_size], pmasks[b : b + batch_size])
        feats.append(backbone.dense_features(x, layer=layer, facet=facet, stride=stride).float().cpu())
        if saliency:
            sals.append(backbone.cls_saliency(x, stride=stride).float().cpu())
    return ObjectFeatures(
        features=torch.cat(feats).numpy(),
        saliency=torch.cat(sals).numpy() if saliency else None,
        masks=pmasks,
        boxes=boxes,
        shapes=[img.shape[:2] for img in images],
        size=size,
        patch=patch,
        stride=stride,
    )
