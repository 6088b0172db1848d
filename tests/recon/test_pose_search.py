"""The pose search: the silhouettes settle the depth reversal, then selection and bundle adjustment
alternate; runs of two searches merge keeping the lower converged loss."""

from __future__ import annotations

import numpy as np
import pytest

from miner_core.geometry.factorization import measurement_matrix, rigid_factorization
from miner_core.geometry.upright import upright_twins
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.candidates import keep_lower, reconstruct_best
from miner_core.recon.optimize import ReconConfig
from miner_core.recon.pose_search import pose_search_report, search_poses
from miner_core.render import silhouette
from tests.geometry.test_upright import level_cameras
from tests.recon.test_coherence import UP, l_shape
from tests.recon.test_reconstruct import face_views, ring

CFG = ReconConfig(iters=120, rays=512, samples=32, seed=0)


@pytest.mark.parametrize("reselect_from", [0.0, 0.5])  # a new field for the reselected run, or a warm start
def test_the_silhouettes_choose_the_twin_whatever_the_order(reselect_from: float) -> None:
    mesh = l_shape()
    cams = level_cameras(UP, 8, seed=5, size=128, dist=2.2)
    masks = [silhouette(mesh.vertices, mesh.faces, c) for c in cams]
    X = mesh.vertices[:8].copy()  # the big box's corners as keypoints
    W, vis = measurement_matrix(np.stack([c.project(X).uv for c in cams]))
    fact = rigid_factorization(W, vis)
    twins = [tw for _, tw in upright_twins(fact, W, 128, 128)]
    R_true = np.stack([c.R for c in cams])

    def err(cameras: list) -> float:
        return rotation_errors(np.stack([c.R for c in cameras]), R_true, allow_reflection=False).median_deg

    right = int(np.argmin([err(tw.cameras) for tw in twins]))
    assert err(twins[right].cameras) < 3.0 and err(twins[1 - right].cameras) > 20.0
    steps: list[tuple[int, int]] = []
    cfg = ReconConfig(iters=CFG.iters, rays=CFG.rays, samples=CFG.samples, seed=CFG.seed, reselect_from=reselect_from)
    found = search_poses(
        masks, twins[::-1], W, fact.inliers, cfg, progress=lambda i, n, loss: steps.append((i, n))
    )  # the wrong twin first
    assert found.init is twins[right]
    kept = "reversed" if twins[right].reflected else "direct"
    other = "direct" if kept == "reversed" else "reversed"
    assert found.coherence[kept] > 0.995 and found.coherence[kept] > found.coherence[other]
    assert found.selection.coherence_after == found.coherence[kept]
    if found.best.chosen in ("keypoints", "silhouette"):
        assert err(found.best.start_cameras) < 3.0  # the kept run started from the right twin's cameras
    assert err(found.best.result.cameras) < 8.0  # and its bundle adjustment stayed near the truth (5-7 deg)
    assert {"keypoints", "silhouette"} <= set(found.best.losses)
    assert found.best.losses[found.best.chosen] == min(found.best.losses.values())
    assert len(found.rounds) == 1
    r = found.rounds[0]
    assert ("reselected" in found.best.losses) == bool(r.selection.changed) == (r.loss is not None)
    assert steps[-1] == (3 * CFG.iters, 3 * CFG.iters)  # two runs and one alternation; ends complete
    assert all(a <= b for a, b in zip([s for s, _ in steps], [s for s, _ in steps[1:]], strict=False))
    rep = pose_search_report(found, [f"v{k}" for k in range(len(cams))])
    assert rep["twin"] == kept and rep["chosen"] == found.best.chosen and len(rep["rounds"]) == 1
    with pytest.raises(ValueError, match="no camera twins"):
        search_poses(masks, [], W, fact.inliers, CFG)


def test_keep_lower_merges_runs() -> None:
    import trimesh

    cube = trimesh.creation.box(extents=(0.7, 0.7, 0.7))
    cams = face_views() + ring(4)
    masks = [silhouette(cube.vertices, cube.faces, c) for c in cams]
    frozen = ReconConfig(iters=60, rays=256, samples=24, optimize_rotation=False, optimize_translation=False,
                         optimize_focal=False, seed=0)  # fmt: skip
    far = [type(c)(R=c.R, t=c.t * np.array([1.0, 1.0, 1.3]), K=c.K, width=c.width, height=c.height) for c in cams]
    a = reconstruct_best(masks, {"far": far}, frozen)
    b = reconstruct_best(masks, {"true": cams}, frozen)
    assert b.losses["true"] < a.losses["far"]
    for m in (keep_lower(a, b), keep_lower(b, a)):
        assert m.chosen == "true" and m.result is b.result and m.start_cameras == cams
        assert m.losses == {"far": a.losses["far"], "true": b.losses["true"]}
        assert set(m.runs) == {"far", "true"} and m.seconds == pytest.approx(a.seconds + b.seconds)
        np.testing.assert_array_equal(m.image_losses, b.image_losses)
    with pytest.raises(ValueError, match="repeat"):
        keep_lower(a, a)


def test_warm_start_goes_on_from_the_kept_field() -> None:
    """The reselected run's warm start: the kept field, the rest of the schedule after ``reselect_from``,
    one finished run whose converged loss is the per-image mean, with progress over its own steps."""
    import trimesh

    from miner_core.recon.candidates import RACE_WINDOW, warm_start
    from miner_core.recon.score import silhouette_bce

    cube = trimesh.creation.box(extents=(0.7, 0.7, 0.7))
    cams = face_views() + ring(4)
    masks = [silhouette(cube.vertices, cube.faces, c) for c in cams]
    cfg = ReconConfig(iters=120, rays=256, samples=24, optimize_rotation=False, optimize_translation=False,
                      optimize_focal=False, seed=0, reselect_from=0.75)  # fmt: skip
    far = [type(c)(R=c.R, t=c.t * np.array([1.0, 1.0, 1.3]), K=c.K, width=c.width, height=c.height) for c in cams]
    kept = reconstruct_best(masks, {"far": far}, cfg)
    steps: list[tuple[int, int]] = []
    run = warm_start(masks, "again", cams, kept.result, cfg, progress=lambda i, n, loss: steps.append((i, n)))
    assert run.chosen == "again" and run.steps == {"again": 30} and len(run.result.losses) == 30
    assert run.result.bound == kept.result.bound and run.start_cameras == cams
    assert steps[0][0] >= 1 and steps[-1] == (30, 30)
    assert run.race["again"] == pytest.approx(float(np.mean(run.result.losses[:RACE_WINDOW])), rel=1e-6)
    np.testing.assert_allclose(run.image_losses, silhouette_bce(run.result.field, masks, cams))
    assert run.losses["again"] == pytest.approx(float(run.image_losses.mean()))
    with pytest.raises(Exception, match="reselect_from"):
        ReconConfig(reselect_from=1.0)
