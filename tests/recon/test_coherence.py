"""Silhouette-coherence pose selection and the best-of-candidates bundle adjustment."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from miner_core.geometry.cameras import Camera, look_at, rotation_angle_deg
from miner_core.geometry.init import PerspectiveInit
from miner_core.geometry.upright import resection_costs, sphere_directions, upright_rotation
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.candidates import keep_lower, reconstruct_best
from miner_core.recon.coherence import SilhouetteCoherence, _dilate_diamond, select_poses, separated_minima
from miner_core.recon.optimize import ReconConfig, reconstruct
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


def _cube_candidates() -> tuple[list[np.ndarray], list[Camera], list[Camera]]:
    """A cube's masks from 12 cameras, those cameras, and a copy with three turned 35 degrees."""
    cube = trimesh.creation.box(extents=(0.7, 0.7, 0.7))
    cams = face_views() + ring(6, elevations=(-35.0, 35.0))
    masks = [silhouette(cube.vertices, cube.faces, c) for c in cams]
    wrong = list(cams)
    for k in (0, 3, 7):  # three cameras turned 35 degrees about their own target
        R, t = look_at(
            cams[k].center @ upright_rotation(np.array([0.6, 0.0, 0.8]), UP).T, np.zeros(3), UP if k != 3 else None
        )
        wrong[k] = Camera(R=R, t=t, K=cams[k].K, width=64, height=64)
    return masks, cams, wrong


FROZEN = ReconConfig(iters=150, rays=512, samples=32, optimize_rotation=False, optimize_translation=False,
                     optimize_focal=False, seed=0)  # fmt: skip


def test_reconstruct_best_keeps_the_lower_converged_loss() -> None:
    masks, cams, wrong = _cube_candidates()
    cfg = replace(FROZEN, race_fraction=1.0)  # no race: every start runs to the end
    steps: list[tuple[int, int]] = []
    best = reconstruct_best(masks, {"wrong": wrong, "true": cams, "again": cams}, cfg,
                            progress=lambda i, n, loss: steps.append((i, n)))  # fmt: skip
    assert best.chosen == "true" and best.start_cameras == cams
    assert best.losses["true"] < best.losses["wrong"]
    np.testing.assert_allclose(best.image_losses, silhouette_bce(best.result.field, masks, best.result.cameras))
    assert best.image_losses.mean() == best.losses["true"]
    assert best.losses["again"] == best.losses["true"] and best.runs["again"] is best.runs["true"]  # ran once
    assert best.steps == {"wrong": 150, "true": 150, "again": 150}
    assert steps[-1] == (2 * 150, 2 * 150)  # two runs reported one after another
    assert [i for i, _ in steps] == sorted(i for i, _ in steps)
    with pytest.raises(ValueError, match="no candidate"):
        reconstruct_best(masks, {}, cfg)


def test_the_race_stops_the_wrong_start_and_the_winner_ends_as_a_whole_run() -> None:
    masks, cams, _ = _cube_candidates()
    # every other camera shifted sideways: silhouettes no single cube explains, a clearly worse start
    wrong = [Camera(R=c.R, t=c.t + np.array([0.25 * (k % 2), 0.0, 0.0]), K=c.K, width=64, height=64)
             for k, c in enumerate(cams)]  # fmt: skip
    cfg = replace(FROZEN, race_fraction=0.4)  # the race point: step 60 of 150
    steps: list[int] = []
    best = reconstruct_best(masks, {"wrong": wrong, "true": cams}, cfg, progress=lambda i, n, loss: steps.append(i))
    assert best.steps == {"wrong": 60, "true": 150} and set(best.losses) == {"true"}
    assert best.race["true"] < best.race["wrong"] / (1 + cfg.race_margin)
    whole = reconstruct(masks, cams, cfg)  # the winner continued from the race point = one run from its start
    assert best.result.losses == whole.losses and best.chosen == "true"
    assert best.race["true"] == pytest.approx(float(np.mean(whole.losses[10:60])), rel=1e-6)
    assert best.runs["wrong"].losses == reconstruct(masks, wrong, replace(cfg, iters=150)).losses[:60]
    assert steps == sorted(steps) and steps[-1] == 2 * 150
    # a margin that covers the gap sends both on, and the converged loss decides
    both = reconstruct_best(masks, {"wrong": wrong, "true": cams}, replace(cfg, race_margin=10.0))
    assert both.steps == {"wrong": 150, "true": 150} and both.chosen == "true"
    # a bar below every score stops them all at the race point: no finished run
    none = reconstruct_best(masks, {"later": wrong}, cfg, bar=best.race["true"])
    assert none.steps == {"later": 60} and none.losses == {} and np.isnan(none.image_losses).all()
    with pytest.raises(ValueError, match="no finished run"):
        keep_lower(none, best)
    kept = keep_lower(best, none)
    assert kept.chosen == "true" and kept.steps == {"wrong": 60, "true": 150, "later": 60}


def _naive_view(coh: SilhouetteCoherence, k: int, cam: Camera) -> tuple[np.ndarray, np.ndarray, int]:
    """Reference projection (one voxel centre at a time in float64, the median depth of the centres in
    front): keep, pix and splat radius of view ``k`` under ``cam``."""
    keep = np.ones(len(coh.points), dtype=bool)
    pix = np.full(len(coh.points), -1, dtype=np.int64)
    carve = _dilate_diamond_reference(coh.masks[k], coh.tolerance_px)
    depths = []
    for n, p in enumerate(coh.points):
        xc = cam.R @ p + cam.t
        if xc[2] <= 1e-9:
            continue
        depths.append(xc[2])
        j, i = (
            int(np.round(xc[0] / xc[2] * cam.K[0, 0] + cam.K[0, 2])),
            int(np.round(xc[1] / xc[2] * cam.K[1, 1] + cam.K[1, 2])),
        )
        if 0 <= i < coh.height and 0 <= j < coh.width:
            pix[n] = i * coh.width + j
            keep[n] = carve[i, j]
    foot = coh.voxel * cam.K[0, 0] / np.median(depths)
    return keep, pix, max(int(np.ceil(foot / 2)), 1)


def _dilate_diamond_reference(mask: np.ndarray, r: int) -> np.ndarray:
    """Binary dilation by the L1 ball of radius ``r`` (scipy's 4-connected dilation iterated ``r`` times)."""
    from scipy.ndimage import binary_dilation

    return binary_dilation(mask, iterations=r) if r > 0 else mask.copy()


def _naive_score(coh: SilhouetteCoherence, views: list[tuple[np.ndarray, np.ndarray, int]], allowed: int = 0) -> float:
    """Reference score: carve by every view (a voxel survives at most ``allowed`` carvings), splat the kept
    centres into each view, dilate by the view's radius and count the silhouette pixels covered."""
    occ = np.sum([~keep for keep, _, _ in views], axis=0) <= allowed
    cover = []
    for (_, pix, r), m in zip(views, coh.masks, strict=True):
        img = np.zeros(coh.height * coh.width, dtype=bool)
        p = pix[occ]
        img[p[p >= 0]] = True
        img = _dilate_diamond_reference(img.reshape(coh.height, coh.width), r)
        cover.append(np.count_nonzero(img & m) / m.sum())
    return float(np.mean(cover))


def _turned(cam: Camera, degrees: tuple[float, ...]) -> list[Camera]:
    """``cam`` moved about the up axis by each of ``degrees``, still looking at the origin (wrong hypotheses)."""
    out = []
    for deg in degrees:
        R, t = look_at(Rotation.from_rotvec(np.radians(deg) * UP).apply(cam.center), np.zeros(3), UP)
        out.append(Camera(R=R, t=t, K=cam.K, width=cam.width, height=cam.height))
    return out


def test_coherence_trials_match_a_naive_reference() -> None:
    """The vectorised projection and the batched trials (carving by the other views shared) against a
    per-voxel projection and a from-scratch score, on a coarse grid so the reference stays quick."""
    mesh = l_shape()
    cams = level_cameras(UP, 5, seed=4, size=64, dist=2.2)
    masks = [silhouette(mesh.vertices, mesh.faces, c) for c in cams]
    coh = SilhouetteCoherence(masks, cams, resolution=14, tolerance_px=1)
    ref = [_naive_view(coh, k, c) for k, c in enumerate(cams)]
    for k, (keep, pix, r) in enumerate(ref):
        v = coh.project(k, cams[k])
        np.testing.assert_array_equal(v.keep, keep)
        np.testing.assert_array_equal(v.pix, pix)
        assert v.radius_px == r
    assert coh.score() == pytest.approx(_naive_score(coh, ref), abs=1e-12)
    k = 2
    hyps = _turned(cams[k], (15.0, 40.0, 120.0))
    got = coh.trials(k, [coh.project(k, h) for h in hyps])
    want = [_naive_score(coh, [*ref[:k], _naive_view(coh, k, h), *ref[k + 1 :]]) for h in hyps]
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert got[0] == coh.trial(k, hyps[0])[0]


def test_tolerant_coherence_matches_the_naive_reference_and_forgives_an_occluded_mask() -> None:
    """``misses``: a voxel survives one carving view in five (floor(0.25 x 4) = 1), the trials against the
    reference; one mask with half the object hidden carves the strict hull, so the other views' coverage
    drops, and the tolerant hull gives it back."""
    mesh = l_shape()
    cams = level_cameras(UP, 5, seed=4, size=64, dist=2.2)
    masks = [silhouette(mesh.vertices, mesh.faces, c) for c in cams]
    coh = SilhouetteCoherence(masks, cams, resolution=14, tolerance_px=1, misses=0.25)
    assert coh.allowed == 1
    ref = [_naive_view(coh, k, c) for k, c in enumerate(cams)]
    assert coh.score() == pytest.approx(_naive_score(coh, ref, allowed=1), abs=1e-12)
    k = 2
    hyps = _turned(cams[k], (15.0, 40.0, 120.0))
    got = coh.trials(k, [coh.project(k, h) for h in hyps])
    want = [_naive_score(coh, [*ref[:k], _naive_view(coh, k, h), *ref[k + 1 :]], allowed=1) for h in hyps]
    np.testing.assert_allclose(got, want, atol=1e-12)

    occluded = [m.copy() for m in masks]
    cols = np.flatnonzero(occluded[0].any(0))
    occluded[0][:, cols[len(cols) // 2] :] = False  # an occluder hides the right half of view 0's object
    whole = SilhouetteCoherence(masks, cams, resolution=32, tolerance_px=1).view_scores()[1:]
    strict = SilhouetteCoherence(occluded, cams, resolution=32, tolerance_px=1).view_scores()[1:]
    tolerant = SilhouetteCoherence(occluded, cams, resolution=32, tolerance_px=1, misses=0.25).view_scores()[1:]
    # measured: whole 1.0 everywhere, strict 0.43-0.68 for the other views, tolerant 1.0
    assert whole.min() == 1.0 and strict.mean() < 0.75  # the occluded mask carves what the others see
    assert tolerant.min() > 0.99


def test_a_splat_wider_than_the_image_fills_it_as_the_reference_dilation_does() -> None:
    """A hypothesis whose splat radius would be over a thousand pixels (a focal 1000x the view's, the principal
    point moved so that one voxel of the hull falls inside the view's silhouette) scores as the reference's
    dilation by that radius does, with the radius capped at H + W - 2, which already covers the image from any
    pixel in it (a dilation thousands of pixels wide took minutes in a profile)."""
    mesh = l_shape()
    cams = level_cameras(UP, 5, seed=4, size=64, dist=2.2)
    masks = [silhouette(mesh.vertices, mesh.faces, c) for c in cams]
    coh = SilhouetteCoherence(masks, cams, resolution=14, tolerance_px=1)
    ref = [_naive_view(coh, j, cam) for j, cam in enumerate(cams)]
    k, c = 2, cams[2]
    hull = np.flatnonzero(np.all([keep for keep, _, _ in ref], axis=0))
    x = coh.points[hull] @ c.R.T + c.t
    n = int(np.argmin(np.hypot(x[:, 0], x[:, 1]) / x[:, 2]))  # the hull's voxel nearest the optical axis
    ys, xs = np.nonzero(masks[k])
    K = c.K.copy()
    K[:2, :2] *= 1000
    K[0, 2] = xs.mean() - x[n, 0] / x[n, 2] * K[0, 0]  # that voxel at the silhouette's centroid
    K[1, 2] = ys.mean() - x[n, 1] / x[n, 2] * K[1, 1]
    wide = Camera(R=c.R, t=c.t, K=K, width=c.width, height=c.height)
    naive_wide = _naive_view(coh, k, wide)
    assert naive_wide[2] > 1000 and naive_wide[0][hull[n]]  # uncapped; the voxel stays in the hull
    view = coh.project(k, wide)
    assert view.radius_px == 64 + 64 - 2
    want = _naive_score(coh, [*ref[:k], naive_wide, *ref[k + 1 :]])
    assert coh.trials(k, [view])[0] == pytest.approx(want, abs=1e-12)
    coh.set_camera(k, wide, view)
    assert coh.view_scores()[k] == pytest.approx(1.0)  # one voxel's splat covers the whole silhouette


def test_diamond_dilation_matches_scipy_at_every_radius() -> None:
    """The iterated 3 x 3 cross (the coverage's dilation) against scipy's 4-connected dilation iterated ``r``
    times, on a sparse image with points at its borders, from radius 0 to past the image's size."""
    rng = np.random.default_rng(3)
    img = rng.random((40, 30)) < 0.01
    img[0, 0] = img[-1, 5] = img[7, -1] = True
    for r in (0, 1, 2, 5, 17, 80):
        got = _dilate_diamond(img.astype(np.uint8), r) > 0
        np.testing.assert_array_equal(got, _dilate_diamond_reference(img, r), err_msg=f"radius {r}")
