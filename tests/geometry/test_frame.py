"""miner_core.geometry.frame: the object at the origin, and the resize policy's pixel maps (closed forms)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera
from miner_core.geometry.frame import (
    pixel_scale_matrix,
    rescale_camera,
    shift_cameras,
    silhouette_centre,
    working_size,
)

K = np.array([[120.0, 0, 47.5], [0, 120.0, 35.5], [0, 0, 1]])


def _looking_at(c: np.ndarray, n: int = 6, dist: float = 3.0) -> list[Camera]:
    """Cameras on a circle around ``c``, each with its optical axis through ``c``."""
    cams = []
    for k in range(n):
        a = 2 * np.pi * k / n
        eye = c + dist * np.array([np.cos(a), 0.3, np.sin(a)])
        z = (c - eye) / np.linalg.norm(c - eye)
        x = np.cross([0.0, -1.0, 0.0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(Camera(R=R, t=-R @ eye, K=K, width=96, height=72))
    return cams


def _sphere_masks(c: np.ndarray, r: float, cams: list[Camera]) -> list[np.ndarray]:
    v, u = np.mgrid[0:72, 0:96]
    out = []
    for cam in cams:
        uv = cam.project(c[None]).uv[0]
        rad = cam.K[0, 0] * r / float((cam.R @ c + cam.t)[2])
        out.append((u - uv[0]) ** 2 + (v - uv[1]) ** 2 <= rad**2)
    return out


class TestSilhouetteCentre:
    def test_finds_a_sphere_off_the_origin(self) -> None:
        c = np.array([0.3, -0.2, 0.5])
        cams = _looking_at(c)
        got = silhouette_centre(_sphere_masks(c, 0.4, cams), cams)
        np.testing.assert_allclose(got, c, atol=0.02)  # pixel rounding of the silhouettes' boxes

    def test_needs_two_views(self) -> None:
        cams = _looking_at(np.zeros(3), n=2)
        with pytest.raises(InputError, match="need 2"):
            silhouette_centre([np.zeros((72, 96), bool), np.zeros((72, 96), bool)], cams)


def test_shift_keeps_every_projection() -> None:
    rng = np.random.default_rng(0)
    c = rng.normal(size=3)
    cams = [Camera(R=Rotation.random(random_state=i).as_matrix(), t=np.array([0.1, 0.2, 6.0]), K=K, width=96,
                   height=72) for i in range(3)]  # fmt: skip
    pts = rng.normal(size=(20, 3))
    for a, b in zip(cams, shift_cameras(cams, c), strict=True):
        np.testing.assert_allclose(a.project(pts).uv, b.project(pts - c).uv, atol=1e-9)
        np.testing.assert_allclose(b.R, a.R)
    back = shift_cameras(shift_cameras(cams, c), -c)
    np.testing.assert_allclose(back[0].t, cams[0].t, atol=1e-12)


class TestResizePolicy:
    def test_working_size(self) -> None:
        assert working_size(320, 240, 160) == (160, 120)
        assert working_size(4000, 3000, 160) == (160, 120)
        assert working_size(3000, 4000, 160) == (120, 160)
        assert working_size(128, 96, 160) == (128, 96)  # never upscaled
        assert working_size(5000, 10, 160) == (160, 1)
        assert working_size(320, 240, None) == (320, 240)

    def test_pixel_map_keeps_the_image_edges(self) -> None:
        A = pixel_scale_matrix(0.5, 0.25)
        # the image spans [-0.5, W - 0.5]: its edges map to the resized image's edges
        for u, v, u2, v2 in ((-0.5, -0.5, -0.5, -0.5), (319.5, 239.5, 159.5, 59.5)):
            np.testing.assert_allclose(A @ [u, v, 1.0], [u2, v2, 1.0])

    def test_rescaled_camera_projects_to_the_mapped_pixel(self) -> None:
        cam = Camera(R=np.eye(3), t=np.array([0.0, 0.0, 4.0]), K=np.array([[800.0, 0, 159.5], [0, 800, 119.5],
                     [0, 0, 1]]), width=320, height=240)  # fmt: skip
        small = rescale_camera(cam, 160, 120)
        pts = np.random.default_rng(1).normal(scale=0.3, size=(10, 3))
        uv = cam.project(pts).uv
        np.testing.assert_allclose(small.project(pts).uv, 0.5 * (uv + 0.5) - 0.5, atol=1e-9)
        np.testing.assert_allclose(rescale_camera(small, 320, 240).K, cam.K, atol=1e-9)
