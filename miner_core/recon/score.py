"""Reprojection error of a reconstruction, per image and per cluster.

Two figures are recorded: the converged loss (mean BCE of the field's silhouette against the mask over
every pixel of the image, as the paper filters by) and ``1 - IoU`` of the extracted mesh's silhouette.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera
from miner_core.recon.camera_params import CameraParams
from miner_core.recon.fields import OccupancyField
from miner_core.recon.volume_render import ray_box, render_rays


@dataclass(frozen=True)
class ReprojectionError:
    """Per-image ``loss`` (BCE) and ``one_minus_iou``; cluster means as properties."""

    loss: NDArray[np.float64]
    one_minus_iou: NDArray[np.float64]

    @property
    def cluster_loss(self) -> float:
        return float(self.loss.mean())

    @property
    def cluster_one_minus_iou(self) -> float:
        return float(self.one_minus_iou.mean())


@torch.no_grad()
def field_silhouettes(field: OccupancyField, cameras: Sequence[Camera], samples: int = 64) -> list[NDArray[np.float64]]:
    """(H, W) silhouette probabilities of the field seen by each camera (full image, no jitter)."""
    params = CameraParams(cameras)
    H, W = cameras[0].height, cameras[0].width
    jj, ii = torch.meshgrid(torch.arange(W), torch.arange(H), indexing="xy")
    uv = torch.stack([jj.reshape(-1), ii.reshape(-1)], dim=1).float()
    out = []
    for k in range(len(cameras)):
        img = torch.full((len(uv),), k, dtype=torch.long)
        o, d = params.rays(img, uv)
        near, far, _ = ray_box(o, d, field.bound)
        probs = torch.cat(
            [
                render_rays(field, o[s], d[s], near[s], far[s], samples, jitter=False).prob
                for s in torch.arange(len(uv)).split(8192)
            ]
        )
        out.append(probs.reshape(H, W).double().numpy())
    return out


def silhouette_bce(
    field: OccupancyField, masks: Sequence[NDArray[np.bool_]], cameras: Sequence[Camera]
) -> NDArray[np.float64]:
    """(F,) mean BCE over every pixel of each image between the field's silhouette and the mask: the
    converged loss the paper filters by."""
    sils = field_silhouettes(field, cameras)
    return np.array(
        [
            float(F.binary_cross_entropy(torch.tensor(s).clamp(1e-5, 1 - 1e-5), torch.tensor(m, dtype=torch.float64)))
            for s, m in zip(sils, masks, strict=True)
        ]
    )


def reprojection_error(
    field: OccupancyField,
    masks: Sequence[NDArray[np.bool_]],
    cameras: Sequence[Camera],
    mesh_ious: NDArray[np.float64],
    loss: NDArray[np.float64] | None = None,
) -> ReprojectionError:
    """Per-image converged BCE of the field and ``1 - IoU`` of the mesh (``mesh_ious`` from meshing);
    ``loss``, when given, is that BCE already computed by :func:`silhouette_bce` for this field."""
    if loss is None:
        loss = silhouette_bce(field, masks, cameras)
    return ReprojectionError(loss=loss, one_minus_iou=1.0 - np.asarray(mesh_ious, dtype=np.float64))
