"""Differentiable perspective cameras for bundle adjustment (torch).

Conventions (docs/design.md): OpenCV camera frame (x right, y down, z forward), world-to-camera
``x_cam = R @ x_world + t``, pixel ``K @ x_cam / z`` with pixel centres at integer coordinates and the
principal point fixed at ``((W - 1) / 2, (H - 1) / 2)``.

Rotation parameterisation (paper Eq. 4 / Zhou et al. 2019): two free 3-vectors ``a1, a2`` (the first
two rows of R at initialisation) become ``r1 = a1 / |a1|``, ``r2 = GS(a2)``, ``r3 = r1 x r2``; the
optimiser moves ``a1, a2`` freely and R stays a rotation.

Focal lengths are optimised in log space at a fixed image scale (a dolly zoom): the translation applied is
``(t_x, t_y, t_z * f / f0)`` for the free parameter ``t`` and initial focal ``f0``, so a change of focal
alone moves the camera along its optical axis and leaves the world origin's pixel and the image scale there
(``f / z``) unchanged; the focal's gradient sees only the change of perspective. (With ``t`` and ``f``
free separately, the silhouettes barely tell focal from distance at 128 px and the focal drifted away from
the truth: on the geometry bench, to 106-151 px against 123-239 px, and optimising it lowered the F1.)
The price: an initial focal that is wrong in scale is now corrected only through ``t_z``, more slowly (the
perturbed-camera bench, focal off by up to 25 %: 0.92 of the oracle's F1 against 0.96).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn

from miner_core.geometry.cameras import Camera


def gram_schmidt_rotation(a: Tensor) -> Tensor:
    """(..., 2, 3) two row vectors -> (..., 3, 3) rotation with rows r1, r2, r1 x r2."""
    r1 = a[..., 0, :] / a[..., 0, :].norm(dim=-1, keepdim=True)
    a2 = a[..., 1, :]
    r2 = a2 - (r1 * a2).sum(-1, keepdim=True) * r1
    r2 = r2 / r2.norm(dim=-1, keepdim=True)
    r3 = torch.cross(r1, r2, dim=-1)
    return torch.stack([r1, r2, r3], dim=-2)


def project_points(points: Tensor, R: Tensor, t: Tensor, focal: Tensor, center: Tensor) -> Tensor:
    """Project world points.

    Args:
        points: (..., N, 3) world coordinates.
        R: (..., 3, 3) world-to-camera rotation; t: (..., 3) translation.
        focal: (...,) focal length in pixels; center: (..., 2) principal point in pixels.

    Returns:
        (..., N, 2) pixel coordinates ``(u, v)``.
    """
    xc = points @ R.transpose(-1, -2) + t[..., None, :]
    return focal[..., None, None] * xc[..., :2] / xc[..., 2:3] + center[..., None, :]


def pixel_rays(uv: Tensor, R: Tensor, t: Tensor, focal: Tensor, center: Tensor) -> tuple[Tensor, Tensor]:
    """Rays through pixels (pixel centres at integers).

    Args:
        uv: (B, 2) pixel coordinates; R (B, 3, 3), t (B, 3), focal (B,), center (B, 2) of each ray's camera.

    Returns:
        origins (B, 3) camera centres ``-R^T t`` and directions (B, 3) ``R^T [(u - cx) / f, (v - cy) / f, 1]``
        in world coordinates: the point ``o + z d`` has camera depth ``z``.
    """
    d_cam = torch.cat([(uv - center) / focal[:, None], torch.ones_like(uv[:, :1])], dim=1)
    Rt = R.transpose(-1, -2)
    origins = -(Rt @ t[:, :, None])[..., 0]
    dirs = (Rt @ d_cam[:, :, None])[..., 0]
    return origins, dirs


class CameraParams(nn.Module):
    """Per-image camera parameters being bundle-adjusted: rotation (two rows), translation, log focal
    (at a fixed image scale, see the module docstring).

    Args:
        cameras: initial cameras (OpenCV, world-to-camera); all of one image size.
        optimize_rotation / optimize_translation / optimize_focal: which groups are free.
    """

    def __init__(
        self,
        cameras: Sequence[Camera],
        optimize_rotation: bool = True,
        optimize_translation: bool = True,
        optimize_focal: bool = True,
    ) -> None:
        super().__init__()
        R = np.stack([c.R for c in cameras])
        self.rot = nn.Parameter(torch.tensor(R[:, :2], dtype=torch.float32), requires_grad=optimize_rotation)
        self.trans = nn.Parameter(
            torch.tensor(np.stack([c.t for c in cameras]), dtype=torch.float32), requires_grad=optimize_translation
        )
        focal = np.array([np.sqrt(c.K[0, 0] * c.K[1, 1]) for c in cameras])
        self.log_focal = nn.Parameter(torch.tensor(np.log(focal), dtype=torch.float32), requires_grad=optimize_focal)
        self.log_focal0: Tensor
        self.register_buffer("log_focal0", self.log_focal.detach().clone())
        center = np.stack([c.K[:2, 2] for c in cameras])
        self.center: Tensor
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32))
        self.width, self.height = cameras[0].width, cameras[0].height

    def rotations(self) -> Tensor:
        """(N, 3, 3) current rotations."""
        return gram_schmidt_rotation(self.rot)

    def focal(self) -> Tensor:
        """(N,) current focal lengths in pixels."""
        return self.log_focal.exp()

    def translations(self) -> Tensor:
        """(N, 3) current translations ``(t_x, t_y, t_z * f / f0)`` (the world origin in each camera's frame)."""
        zoom = (self.log_focal - self.log_focal0).exp()
        return torch.cat([self.trans[:, :2], self.trans[:, 2:] * zoom[:, None]], dim=1)

    def rays(self, image: Tensor, uv: Tensor) -> tuple[Tensor, Tensor]:
        """World rays of pixels ``uv`` (B, 2) in images ``image`` (B,) (see :func:`pixel_rays`)."""
        R = self.rotations()[image]
        return pixel_rays(uv, R, self.translations()[image], self.focal()[image], self.center[image])

    def to_cameras(self) -> list[Camera]:
        """The current parameters as :class:`~miner_core.geometry.cameras.Camera` objects (float64)."""
        R = self.rotations().detach().double().cpu().numpy()
        t = self.translations().detach().double().cpu().numpy()
        f = self.focal().detach().double().cpu().numpy()
        c = self.center.detach().double().cpu().numpy()
        out = []
        for i in range(len(R)):
            K = np.array([[f[i], 0.0, c[i, 0]], [0.0, f[i], c[i, 1]], [0.0, 0.0, 1.0]])
            out.append(Camera(R=R[i], t=t[i], K=K, width=self.width, height=self.height))
        return out
