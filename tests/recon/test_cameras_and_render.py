"""Differentiable cameras and ray rendering: gradcheck, back-projection, pixel centres, ray-box."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.recon.camera_params import CameraParams, gram_schmidt_rotation, pixel_rays, project_points
from miner_core.recon.fields import FIELDS, GridField, MLPField
from miner_core.recon.volume_render import ray_box, render_rays


def test_gradcheck_projection_and_parameterisation() -> None:
    torch.manual_seed(0)
    a = torch.randn(2, 2, 3, dtype=torch.float64, requires_grad=True)
    t = torch.tensor([[0.1, -0.2, 4.0], [0.3, 0.1, 5.0]], dtype=torch.float64, requires_grad=True)
    f = torch.tensor([100.0, 120.0], dtype=torch.float64, requires_grad=True)
    c = torch.tensor([[31.5, 31.5], [31.5, 31.5]], dtype=torch.float64)
    X = torch.randn(2, 5, 3, dtype=torch.float64, requires_grad=True)

    def fn(a: torch.Tensor, t: torch.Tensor, f: torch.Tensor, X: torch.Tensor) -> torch.Tensor:
        return project_points(X, gram_schmidt_rotation(a), t, f, c)

    assert torch.autograd.gradcheck(fn, (a, t, f, X))
    R = gram_schmidt_rotation(a)
    np.testing.assert_allclose((R @ R.transpose(-1, -2)).detach(), np.eye(3)[None].repeat(2, 0), atol=1e-12)
    assert torch.allclose(torch.det(R), torch.ones(2, dtype=torch.float64))


def test_projection_matches_numpy_camera() -> None:
    R = Rotation.random(random_state=4).as_matrix()
    cam = Camera(R, np.array([0.1, 0.2, 3.0]), intrinsics(90.0, 64, 48), 64, 48)
    X = np.random.default_rng(0).normal(size=(7, 3)) * 0.3
    uv = project_points(
        torch.tensor(X), torch.tensor(R), torch.tensor(cam.t), torch.tensor(90.0), torch.tensor(cam.K[:2, 2])
    )
    np.testing.assert_allclose(uv.numpy(), cam.project(X).uv, rtol=1e-10)


def test_backprojected_point_lies_on_its_ray_at_its_depth() -> None:
    R, t = look_at(np.array([1.0, 1.5, -3.0]), np.zeros(3))
    cam = Camera(R, t, intrinsics(80.0, 64, 64), 64, 64)
    X = np.array([[0.2, -0.1, 0.3], [-0.3, 0.25, -0.1]])
    p = cam.project(X)
    params = CameraParams([cam, cam])
    o, d = params.rays(torch.tensor([0, 1]), torch.tensor(p.uv, dtype=torch.float32))
    back = o.detach().double() + torch.tensor(p.depth)[:, None] * d.detach().double()
    np.testing.assert_allclose(back.numpy(), X, atol=1e-5)


def test_focal_change_keeps_the_origin_pixel_and_image_scale() -> None:
    """Focal at fixed image scale: doubling f alone doubles the origin's depth (the camera moves along its
    axis), keeps the origin's pixel and the scale f / z there, and moves other points only by the change of
    perspective (closed form)."""
    R, t = look_at(np.array([1.0, 1.5, -3.0]), np.array([0.1, 0.0, 0.05]))
    cam = Camera(R, t, intrinsics(80.0, 64, 64), 64, 64)
    params = CameraParams([cam])
    with torch.no_grad():
        params.log_focal += np.log(2.0)
    new = params.to_cameras()[0]
    assert new.K[0, 0] == pytest.approx(160.0, rel=1e-6)
    np.testing.assert_allclose(new.t, [t[0], t[1], 2 * t[2]], rtol=1e-6)
    np.testing.assert_allclose(new.R, cam.R, atol=1e-6)
    origin = np.zeros((1, 3))
    np.testing.assert_allclose(new.project(origin).uv, cam.project(origin).uv, atol=1e-4)
    X = np.array([[0.3, -0.2, 0.1]])
    xc = R @ X[0] + t
    expect = 160.0 * xc[:2] / (xc[2] + t[2]) + cam.K[:2, 2]  # depth + t_z, focal 2 f
    np.testing.assert_allclose(new.project(X).uv[0], expect, atol=1e-3)
    o, d = params.rays(torch.tensor([0]), torch.tensor(new.project(X).uv, dtype=torch.float32))
    back = o.detach().double() + torch.tensor(new.project(X).depth)[:, None] * d.detach().double()
    np.testing.assert_allclose(back.numpy(), X, atol=1e-5)  # rays use the same translation


def test_pixel_centre_convention() -> None:
    """Pixel (row i, col j) is sampled at (u, v) = (j, i): the centre pixel of an odd image looks along +z."""
    cam = Camera(np.eye(3), np.zeros(3), intrinsics(50.0, 33, 33), 33, 33)
    _o, d = pixel_rays(
        torch.tensor([[16.0, 16.0], [0.0, 16.0]]),
        torch.eye(3)[None].repeat(2, 1, 1),
        torch.zeros(2, 3),
        torch.full((2,), 50.0),
        torch.tensor(cam.K[:2, 2]).float()[None].repeat(2, 1),
    )
    np.testing.assert_allclose(d[0].numpy(), [0, 0, 1], atol=1e-7)
    np.testing.assert_allclose(d[1].numpy(), [-16 / 50, 0, 1], atol=1e-7)  # column 0 is left (-x)


def test_ray_box() -> None:
    o = torch.tensor([[0.0, 0.0, -5.0], [3.0, 3.0, -5.0]])
    d = torch.tensor([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    near, far, hit = ray_box(o, d, 1.0)
    assert hit.tolist() == [True, False]
    assert near[0].item() == pytest.approx(4.0) and far[0].item() == pytest.approx(6.0)


def test_render_constant_density_closed_form() -> None:
    """A constant density sigma in the cube: p = 1 - exp(-sigma * chord)."""

    class Const(GridField):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.full(x.shape[:-1], 0.7) * self.inside(x)

    fld = Const(1.0, (4,))
    o = torch.tensor([[0.0, 0.0, -4.0]])
    d = torch.tensor([[0.0, 0.0, 1.0]])
    near, far, _ = ray_box(o, d, 1.0)
    out = render_rays(fld, o, d, near, far, 256, jitter=False)
    assert out.prob.item() == pytest.approx(1 - math.exp(-0.7 * 2.0), rel=1e-4)
    assert out.depth.item() > 3.0 and out.depth.item() < 5.0


def test_barf_weights_and_registry() -> None:
    m = MLPField(1.0, frequencies=10)
    m.set_progress(0.0)
    w = m.encoding_weights()
    assert w[0] == 1.0 and w[1:].abs().sum() == 0  # alpha = 1: only the lowest frequency is on
    m.alpha = 3.5
    w = m.encoding_weights()
    np.testing.assert_allclose(w[:3].numpy(), [1.0, 1.0, 1.0])
    assert w[3].item() == pytest.approx((1 - math.cos(math.pi * 0.5)) / 2)
    assert w[4:].abs().sum() == 0
    m.set_progress(1.0)
    assert m.alpha == 10.0 and torch.all(m.encoding_weights() == 1)
    enc = m.encode(torch.zeros(2, 3))
    assert enc.shape == (2, 63)
    assert set(FIELDS.names()) == {"grid", "mlp"}
