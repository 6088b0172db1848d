"""Meshing and reconstruction from known cameras, and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.metrics.cameras import silhouette_iou
from miner_core.recon.fields import OccupancyField
from miner_core.recon.mesh import extract_mesh, lattice_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct
from miner_core.recon.score import reprojection_error
from miner_core.render import silhouette


def ring(n: int, size: int = 64, elevations: tuple[float, ...] = (15.0, 30.0, 45.0)) -> list[Camera]:
    out = []
    for k in range(n):
        az, el = 2 * np.pi * k / n + 0.3, np.radians(elevations[k % len(elevations)])
        eye = 2.6 * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        R, t = look_at(eye, np.zeros(3))
        out.append(Camera(R, t, intrinsics(70.0, size, size), size, size))
    return out


def face_views(size: int = 64) -> list[Camera]:
    """Cameras looking at the origin along each of the six axes (a cube's hull from these is the cube)."""
    out = []
    for axis in np.vstack([np.eye(3), -np.eye(3)]):
        up = np.array([0.0, 0.0, 1.0]) if abs(axis[1]) > 0.5 else None
        R, t = look_at(3.0 * axis, np.zeros(3), up)
        out.append(Camera(R, t, intrinsics(70.0, size, size), size, size))
    return out


def test_marching_cubes_sphere_area() -> None:
    res, B, r = 96, 1.0, 0.6
    voxel = 2 * B / res
    ax = np.linspace(-B + voxel / 2, B - voxel / 2, res)
    x, y, z = np.meshgrid(ax, ax, ax, indexing="ij")
    occ = np.clip(0.5 + (r - np.sqrt(x**2 + y**2 + z**2)) / voxel, 0, 1)  # smooth analytic occupancy
    m = lattice_mesh(occ, 0.5, B, voxel)
    assert m is not None
    assert abs(m.area - 4 * np.pi * r**2) / (4 * np.pi * r**2) < 0.02
    np.testing.assert_allclose(m.centroid, 0, atol=voxel / 4)


def test_cube_from_true_cameras() -> None:
    cube = trimesh.creation.box(extents=(0.7, 0.7, 0.7))
    cams = face_views() + ring(6, elevations=(-35.0, 35.0))  # the six face views and six oblique ones
    masks = [silhouette(cube.vertices, cube.faces, c) for c in cams]
    cfg = ReconConfig(
        iters=400,
        rays=512,
        samples=32,
        optimize_rotation=False,
        optimize_translation=False,
        optimize_focal=False,
        seed=0,
    )
    res = reconstruct(masks, cams, cfg)
    fm = extract_mesh(res.field, masks, res.cameras, resolution=48)
    # volumetric IoU with the cube by point sampling of the solid that was meshed
    pts = np.random.default_rng(0).uniform(-0.6, 0.6, (20000, 3))
    g = fm.grid
    idx = np.clip(np.round((pts - g.origin) / g.voxel).astype(int), 0, g.occupancy.shape[0] - 1)
    inside_pred = g.occupancy[idx[:, 0], idx[:, 1], idx[:, 2]]
    inside_gt = np.all(np.abs(pts) <= 0.35, axis=1)
    iou = (inside_pred & inside_gt).sum() / (inside_pred | inside_gt).sum()
    assert iou >= 0.9
    assert fm.ious.mean() > 0.9
    err = reprojection_error(res.field, masks, res.cameras, fm.ious)
    assert err.cluster_loss < 0.1 and err.cluster_one_minus_iou < 0.1
    for c0, c1 in zip(cams, res.cameras, strict=True):  # frozen cameras come back unchanged
        np.testing.assert_allclose(c1.R, c0.R, atol=1e-6)


class TestBadInput:
    def test_errors_name_the_image(self) -> None:
        cams = ring(3)
        good = np.zeros((64, 64), bool)
        good[20:40, 20:40] = True
        with pytest.raises(InputError, match=r"b\.png: mask is 32x32 but its image is 64x64"):
            reconstruct([good, np.zeros((32, 32), bool), good], cams, ReconConfig(iters=1), names=["a", "b.png", "c"])
        with pytest.raises(InputError, match="c: mask is empty"):
            reconstruct([good, good, np.zeros((64, 64), bool)], cams, ReconConfig(iters=1), names=["a", "b", "c"])
        with pytest.raises(InputError, match="a: mask is full"):
            reconstruct([np.ones((64, 64), bool), good, good], cams, ReconConfig(iters=1), names=["a", "b", "c"])
        with pytest.raises(InputError, match="at least 3 views"):
            reconstruct([good, good], cams[:2], ReconConfig(iters=1))

    def test_unknown_backend(self) -> None:
        with pytest.raises(Exception, match="valid names: grid, mlp"):
            ReconConfig(backend="nerf")


def test_empty_field_has_no_mesh() -> None:
    class Empty(OccupancyField):
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.zeros(x.shape[:-1])

    with pytest.raises(ValueError, match="empty"):
        extract_mesh(Empty(1.0), [np.zeros((64, 64), bool)], ring(1), resolution=16)
    assert silhouette_iou(np.zeros((2, 2), bool), np.zeros((2, 2), bool)) == 1.0


def test_pixel_pools_sample_each_image_uniformly_from_its_own_pool() -> None:
    """The step loop's sampler (no host sync): images uniform, pixels uniform within the drawn image's pool,
    never outside it; checked against the expected counts (a chi-square bound at p ~ 1e-6)."""
    import torch

    from miner_core.recon.optimize import pixel_pools

    pools = [torch.tensor([3, 7]), torch.tensor([0, 1, 2, 4, 5]), torch.tensor([9])]
    pp = pixel_pools(pools)
    img, pix = pp.sample(60_000, torch.Generator().manual_seed(0))
    for i, pool in enumerate(pools):
        got = pix[img == i]
        assert set(got.tolist()) == set(pool.tolist())  # only its own pixels, every one of them
        counts = torch.bincount(got, minlength=10)[pool].double()
        expected = len(got) / len(pool)
        chi2 = float(((counts - expected) ** 2 / expected).sum()) if len(pool) > 1 else 0.0
        assert chi2 < 30.0, (i, counts.tolist())
    n_per_image = torch.bincount(img, minlength=3).double()
    assert float(((n_per_image - 20_000) ** 2 / 20_000).sum()) < 30.0, n_per_image.tolist()
    with pytest.raises(InputError, match="empty"):
        pixel_pools([torch.tensor([1]), torch.tensor([], dtype=torch.long)])


def test_bundle_adjustment_in_pieces_is_one_run() -> None:
    """Stopping and resuming a run (as the candidate race does) changes nothing: the same losses, field and
    cameras as one call to the end, through a coarse-to-fine level change and the camera warm-up."""
    from miner_core.recon.optimize import BundleAdjustment

    cube = trimesh.creation.box(extents=(0.7, 0.7, 0.6))
    cams = ring(5)
    masks = [silhouette(cube.vertices, cube.faces, c) for c in cams]
    cfg = ReconConfig(iters=90, rays=256, samples=16, patches=16, seed=3)
    whole = reconstruct(masks, cams, cfg)
    ba = BundleAdjustment(masks, cams, cfg)
    seen: list[int] = []
    for until in (7, 40, 40, 1000):  # repeated and past-the-end stops are harmless
        ba.run(until, progress=lambda i, n, loss: seen.append(i))
        if until == 40:
            assert ba.step == 40 and not ba.done and len(ba.result().losses) == 40
    assert ba.done and ba.step == cfg.iters and seen[-1] == cfg.iters and seen == sorted(set(seen))
    piece = ba.result()
    assert piece.losses == whole.losses
    torch.testing.assert_close(piece.field.state_dict()["logits"], whole.field.state_dict()["logits"], rtol=0, atol=0)
    for a, b in zip(piece.cameras, whole.cameras, strict=True):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.K, b.K)
    assert ba.recent_loss(10) == pytest.approx(float(np.mean(whole.losses[-10:])), rel=1e-6)


def test_warm_start_regrows_what_a_wrong_view_carved() -> None:
    """A field fitted with one view's camera wrong (turned 90 degrees about the vertical: that view's
    silhouette carves at the box's long side) is continued with the true cameras from half of the
    schedule: the half-length run recovers the silhouettes of every view, the wrong one's included, as well
    as a whole run from a new field does; the given field is copied, not changed."""
    from miner_core.recon.optimize import BundleAdjustment
    from miner_core.recon.score import silhouette_bce

    box = trimesh.creation.box(extents=(1.0, 0.3, 0.3))
    cams = ring(8)
    masks = [silhouette(box.vertices, box.faces, c) for c in cams]
    turn = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # 90 deg about the world's y
    wrong = [Camera(cams[0].R @ turn, cams[0].t, cams[0].K, 64, 64), *cams[1:]]
    frozen = {"optimize_rotation": False, "optimize_translation": False, "optimize_focal": False}
    cfg = ReconConfig(iters=300, rays=512, samples=32, seed=1, **frozen)  # type: ignore[arg-type]
    kept = reconstruct(masks, wrong, cfg)

    def ious(field: OccupancyField) -> np.ndarray:
        return extract_mesh(field, masks, cams, resolution=48).ious

    carved = ious(kept.field)
    assert carved[0] < 0.9  # the wrong view carved the box (the seven others outvote it in part)
    before = kept.field.state_dict()["logits"].clone()
    ba = BundleAdjustment(masks, cams, cfg, field=kept.field, start_step=150)
    assert ba.bound == kept.bound and ba.step == 150 and not ba.done
    ba.run()
    warm = ba.result()
    torch.testing.assert_close(kept.field.state_dict()["logits"], before, rtol=0, atol=0)
    assert len(warm.losses) == 150 and ba.done
    fresh = reconstruct(masks, cams, cfg)
    recovered = ious(warm.field)
    assert recovered.min() > 0.9 and recovered[0] > carved[0] + 0.03
    assert silhouette_bce(warm.field, masks, cams).mean() <= 1.1 * silhouette_bce(fresh.field, masks, cams).mean()
    with pytest.raises(InputError, match="start_step"):
        BundleAdjustment(masks, cams, cfg, start_step=300)
