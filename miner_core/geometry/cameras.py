"""Pinhole cameras in the OpenCV convention.

Frames and conventions (used by every module that takes a camera):

* Camera frame: x right, y down, z forward (OpenCV).
* Extrinsics are world-to-camera: ``x_cam = R @ x_world + t``; the camera centre is ``-R.T @ t``.
* Pixels: ``[u, v, 1] ~ K @ x_cam / z``, u along columns, v along rows, in the image's own pixel frame.
  Pixel centres sit at integer coordinates: pixel ``(row i, col j)`` is sampled at ``u = j, v = i``; an
  image of width W spans ``u`` in ``[-0.5, W - 0.5]`` and its centre is ``(W - 1) / 2``.
* World frame of the synthetic world: y up, objects centred at the origin with longest side 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Camera:
    """A perspective camera (OpenCV frame, world-to-camera extrinsics).

    Attributes:
        R: (3, 3) rotation, world to camera.
        t: (3,) translation, world to camera, in world units.
        K: (3, 3) intrinsics in pixels of this image (pixel centres at integers).
        width: image width in pixels.
        height: image height in pixels.
    """

    R: FloatArray
    t: FloatArray
    K: FloatArray
    width: int
    height: int

    def __post_init__(self) -> None:
        for name, shape in (("R", (3, 3)), ("t", (3,)), ("K", (3, 3))):
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != shape or not np.all(np.isfinite(arr)):
                raise InputError(f"camera.{name}", f"expected finite array of shape {shape}, got {arr.shape}")
            object.__setattr__(self, name, arr)

    @property
    def center(self) -> FloatArray:
        """(3,) camera centre in world coordinates."""
        return np.asarray(-self.R.T @ self.t)

    def to_camera(self, points: FloatArray) -> FloatArray:
        """(N, 3) world points to (N, 3) camera-frame points."""
        return np.asarray(points, dtype=np.float64) @ self.R.T + self.t

    def project(self, points: FloatArray) -> Projection:
        """Project (N, 3) world points; returns pixel coordinates (N, 2) and depths z (N,)."""
        cam = self.to_camera(points)
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            hom = cam @ self.K.T
            uv = hom[:, :2] / hom[:, 2:3]
        return Projection(uv=uv, depth=z)

    def to_json(self) -> dict[str, list[float] | list[list[float]]]:
        """``{"R": 3x3, "t": 3, "K": 3x3}`` as nested lists."""
        return {"R": self.R.tolist(), "t": self.t.tolist(), "K": self.K.tolist()}


@dataclass(frozen=True)
class Projection:
    """Result of :meth:`Camera.project`: ``uv`` (N, 2) pixels, ``depth`` (N,) camera-frame z."""

    uv: FloatArray
    depth: FloatArray


def intrinsics(focal: float, width: int, height: int) -> FloatArray:
    """(3, 3) K with square pixels, focal length ``focal`` in pixels, principal point at the image centre
    ``((W - 1) / 2, (H - 1) / 2)`` (pixel centres at integers)."""
    return np.array(
        [[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]], dtype=np.float64
    )


def look_at(eye: FloatArray, target: FloatArray, up: FloatArray | None = None) -> tuple[FloatArray, FloatArray]:
    """World-to-camera (R, t) of a camera at ``eye`` looking at ``target`` (OpenCV frame).

    The camera's y axis (down in the image) points along ``-up`` projected onto the image plane; ``up``
    defaults to world +y. Returns ``R`` (3, 3) with rows (x_cam, y_cam, z_cam) in world coordinates and
    ``t = -R @ eye``.
    """
    eye = np.asarray(eye, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    up_v = np.array([0.0, 1.0, 0.0]) if up is None else np.asarray(up, dtype=np.float64)
    z = target - eye
    norm = np.linalg.norm(z)
    if norm < 1e-12:
        raise InputError("look_at", "eye and target coincide")
    z = z / norm
    y = -(up_v - np.dot(up_v, z) * z)
    ny = np.linalg.norm(y)
    if ny < 1e-9:
        raise InputError("look_at", "viewing direction is parallel to up")
    y = y / ny
    x = np.cross(y, z)
    R = np.stack([x, y, z])
    return R, -R @ eye


def rotation_angle_deg(R1: FloatArray, R2: FloatArray) -> float:
    """Geodesic angle in degrees between two rotations, ``arccos((tr(R1^T R2) - 1) / 2)``, computed as
    ``2 arcsin(|R1 - R2|_F / (2 sqrt 2))`` which is accurate for small angles too."""
    d = float(np.linalg.norm(np.asarray(R1, dtype=np.float64) - np.asarray(R2, dtype=np.float64)))
    return float(np.degrees(2.0 * np.arcsin(min(d / (2.0 * np.sqrt(2.0)), 1.0))))
