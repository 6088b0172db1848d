"""Silhouette-coherence pose selection and the best-of-candidates bundle adjustment."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from miner_core.cameras import Camera, look_at, rotation_angle_deg
from miner_core.geometry.init import PerspectiveInit
from miner_core.geometry.upright import resection_costs, sphere_directions, upright_rotation
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.candidates import reconstruct_best
from miner_core.recon.coherence import SilhouetteCoherence, select_poses, separated_minima
from miner_core.recon.optimize import ReconConfig
from miner_core.recon.score import silhouette_bce
from miner_core.render import silhouette
from tests.geometry.test_upright import level_cameras
from tests.recon.test_reconstruct import face_views, ring

UP = np.array([0.0, 1.0, 0.0])


def l_shape() -> trimesh.Trimesh:
    """A box with a smaller box on one side: no rotational symmetry, so the silhouettes fix the poses."""
    a = trimesh.creation.box(extents=(0.8, 0.4, 0.4))
    b = trimesh.creation.box(extents=(0.3, 0.5, 0.3))
    b.apply_translation([0.25, 0.45, 0.05])
    return trimesh.util.concatenate([a, b])


def test_separated_minima_are_lowest_and_apart() -> None:
    d = sphere_directions(400)
    a, b = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    ang = np.degrees(np.arccos(np.clip(d @ np.stack([a, b]).T, -1, 1)))  # (400, 2)
    cost = np.minimum(ang[:, 0], ang[:, 1] + 0.5)
    cost[int(np.argmax(d @ np.array([0.0, 1.0, 0.0])))] = np.inf  # infinite costs are never kept
    idx = separated_minima(d, cost, 2, 30.0)
    assert idx[0] == int(np.argmin(cost))  # the global minimum first, next to a
    assert np.degrees(np.arccos(d[idx[1]] @ b)) < 8.0  # then the other basin, not a neighbour of the first
    many = separated_minima(d, cost, 50, 15.0)
    assert np.all(np.isfinite(cost[many])) and len(many) > 10
    G = d[many] @ d[many].T
    assert np.all(G[~np.eye(len(many), dtype=bool)] < np.cos(np.radians(15.0)) + 1e-12)
    assert list(cost[many]) == sorted(cost[many])


def test_coherence_is_highest_at_the_true_cameras() -> None:
    mesh = l_shape()
    cams = level_cameras(UP, 10, seed=3, size=128, dist=2.2)
    masks = [silhouette(mesh.vertices, mesh.faces, c) for c in cams]
    for tol, floor in ((0, 0.98), (3, 0.999)):
        coh = SilhouetteCoherence(masks, cams, tolerance_px=tol)
        true = coh.score()
        assert coh.view_scores().min() > floor  # the true hull covers every silhouette (up to voxelisation)
        scores = []
        for deg in (10.0, 20.0, 45.0, 90.0, 180.0):  # one camera orbited about the up axis, still on target
            R, t = look_at(Rotation.from_rotvec(np.radians(deg) * UP).apply(cams[0].center), np.zeros(3), UP)
            scores.append(coh.trial(0, Camera(R=R, t=t, K=cams[0].K, width=128, height=128))[0])
        assert max(scores) <= true and max(scores[2:]) < true - 0.03, (
            tol,
            scores,
        )  # 45 degrees and more: clearly lower
        if tol == 0:
            assert max(scores) < true  # without tolerance even 10 degrees cut into the object
        assert coh.score() == true  # a trial commits nothing


def wrong_level_camera(cam: Camera, X: np.ndarray, obs: np.ndarray, deg: float) -> Camera:
    """A level camera turned by ``deg`` about the up axis, translation solved from the keypoints."""
    d = np.cos(np.radians(deg)) * cam.R[2] + np.sin(np.radians(deg)) * np.cross(UP, cam.R[2])
    Rs, T, _, _ = resection_costs(X, obs, UP, cam.K, d[None] / np.linalg.norm(d))
    return Camera(R=Rs[0], t=T[0], K=cam.K, width=cam.width, height=cam.height)


def test_select_poses_recovers_views_the_keypoints_got_wrong() -> None:
    mesh = l_shape()
    cams = level_cameras(UP, 10, seed=5, size=128, dist=2.2)
    masks = [silhouette(mesh.vertices, mesh.faces, c) for c in cams]
    X = mesh.vertices[:8].copy()  # the big box's corners as keypoints
    W = np.concatenate([c.project(X).uv.T for c in cams])  # (2F, P), noiseless
    start = list(cams)
    for k, deg in ((0, 60.0), (4, -40.0)):  # two views in a wrong basin of the keypoint cost
        start[k] = wrong_level_camera(cams[k], X, W[2 * k : 2 * k + 2].T, deg)
    init = PerspectiveInit(start, X, np.zeros(len(cams)))
    before = rotation_errors(np.stack([c.R for c in start]), np.stack([c.R for c in cams])).errors_deg
    assert before[0] > 30 and before[4] > 30
    sel = select_poses(masks, init, W, np.ones((len(cams), len(X)), bool))
    err = np.array([rotation_angle_deg(a.R, b.R) for a, b in zip(sel.cameras, cams, strict=True)])
    assert err.max() < 6.0  # the grid spacing is about 5 degrees: each view at a direction next to its own
    assert {0, 4} <= set(sel.changed)
    assert sel.coherence_after > sel.coherence_before
    assert sel.hypotheses == [20] * len(cams)


def test_select_poses_needs_level_cameras() -> None:
    rolls = (10.0, -20.0, 15.0, 30.0)  # each camera rolled about its own axis: no common up direction
    tilted = [
        Camera(R=Rotation.from_euler("z", r, degrees=True).as_matrix() @ c.R, t=c.t, K=c.K, width=64, height=64)
        for c, r in zip(ring(4), rolls, strict=True)
    ]
    masks = [np.pad(np.ones((20, 20), bool), 22) for _ in tilted]
    init = PerspectiveInit(tilted, np.zeros((4, 3)), np.zeros(4))
    with pytest.raises(ValueError, match="level cameras"):
        select_poses(masks, init, np.zeros((8, 4)), np.ones((4, 4), bool))


def test_reconstruct_best_keeps_the_lower_converged_loss() -> None:
    cube = trimesh.creation.box(extents=(0.7, 0.7, 0.7))
    cams = face_views() + ring(6, elevations=(-35.0, 35.0))
    masks = [silhouette(cube.vertices, cube.faces, c) for c in cams]
    wrong = list(cams)
    for k in (0, 3, 7):  # three cameras turned 35 degrees about their own target
        R, t = look_at(
            cams[k].center @ upright_rotation(np.array([0.6, 0.0, 0.8]), UP).T, np.zeros(3), UP if k != 3 else None
        )
        wrong[k] = Camera(R=R, t=t, K=cams[k].K, width=64, height=64)
    cfg = ReconConfig(iters=150, rays=512, samples=32, optimize_rotation=False, optimize_translation=False,
                      optimize_focal=False, seed=0)  # fmt: skip
    steps: list[tuple[int, int]] = []
    best = reconstruct_best(masks, {"wrong": wrong, "true": cams, "again": cams}, cfg,
                            progress=lambda i, n, loss: steps.append((i, n)))  # fmt: skip
    assert best.chosen == "true" and best.start_cameras == cams
    assert best.losses["true"] < best.losses["wrong"]
    np.testing.assert_allclose(best.image_losses, silhouette_bce(best.result.field, masks, best.result.cameras))
    assert best.image_losses.mean() == best.losses["true"]
    assert best.losses["again"] == best.losses["true"] and best.runs["again"] is best.runs["true"]  # ran once
    assert steps[-1] == (2 * 150, 2 * 150)  # two runs reported one after another
    with pytest.raises(ValueError, match="no candidate"):
        reconstruct_best(masks, {}, cfg)
