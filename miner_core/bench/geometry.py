"""The ``geometry`` suite: cameras and shapes from corrupted oracle keypoints against the oracle hull."""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera
from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import evaluate_shape
from miner_core.synthetic.scene import Scene

if TYPE_CHECKING:
    from miner_core.geometry.init import PerspectiveInit
    from miner_core.recon.candidates import BestReconstruction
    from miner_core.recon.optimize import ReconConfig

from miner_core.bench.common import geometry_instances, geometry_world, peak_rss_mib, search_inputs


def _with_focal(cam: Camera, K: NDArray[np.float64]) -> Camera:
    """``cam`` with intrinsics ``K``, moved along its axis so that the object keeps its image size."""
    s = float(K[0, 0] / cam.K[0, 0])
    return Camera(R=cam.R, t=cam.t * s, K=K, width=cam.width, height=cam.height)


def _anchors(inst: Any) -> NDArray[np.float64]:
    return np.array([p.anchor for p in inst.parts], dtype=np.float64)


@dataclass(frozen=True)
class _GeometryViews:
    """One instance's views in the geometry bench: its true mesh, masks, true cameras and their rotations."""

    gt: trimesh.Trimesh
    masks: list[NDArray[np.bool_]]
    cams: list[Camera]
    R_gt: NDArray[np.float64]

    def rot_err(self, cameras: list[Camera], keep: list[int]) -> float:
        """Median rotation error (degrees) of ``cameras`` against the true cameras of views ``keep``."""
        from miner_core.metrics.cameras import rotation_errors

        return rotation_errors(np.stack([c.R for c in cameras]), self.R_gt[keep], allow_reflection=False).median_deg

    def f1_of(self, field_res: Any, ms: list[Any], align: bool) -> float:
        """F1 against the true mesh of the mesh extracted from a reconstruction."""
        from miner_core.recon.mesh import extract_mesh

        fm = extract_mesh(field_res.field, ms, field_res.cameras)
        return float(evaluate_shape(fm.mesh, self.gt, align=align).f1)


def _geometry_views(scene: Scene, inst: Any) -> _GeometryViews:
    """The true mesh, masks and cameras of all of ``inst``'s views."""
    from miner_core.io.images import read_mask

    ims = scene.images_of(inst.id)
    gt = load_mesh(scene.path(inst.mesh))
    masks = [read_mask(scene.path(i.mask)) for i in ims]
    cams = [scene.camera(i) for i in ims]
    return _GeometryViews(gt, masks, cams, np.stack([c.R for c in cams]))


def _frozen_cameras() -> ReconConfig:
    """Bundle adjustment that adjusts no camera (the field only)."""
    from miner_core.recon.optimize import ReconConfig

    return ReconConfig(optimize_rotation=False, optimize_translation=False, optimize_focal=False)


def _oracle_figures(views: _GeometryViews, frozen: ReconConfig) -> dict[str, Any]:
    """The oracle hull's F1 and the F1 of the field fitted with the true cameras (``frozen``)."""
    from miner_core.evaluation.oracle import visual_hull
    from miner_core.recon.optimize import reconstruct

    masks, cams = views.masks, views.cams
    return {
        "oracle_f1": float(evaluate_shape(visual_hull(masks, cams).to_mesh(), views.gt, align=False).f1),
        "f1_gt_cameras": views.f1_of(reconstruct(masks, cams, frozen), masks, False),
    }


def _keypoint_diagnostics(
    views: _GeometryViews, inst: Any, inp: dict[str, Any]
) -> tuple[dict[str, Any], PerspectiveInit]:
    """Rotation errors of the factorization (orthographic; keypoint-refined; the keypoints' own optimum from
    the true poses), the rejected entries and injected outliers; with the paper's Eq. 4 cameras."""
    from miner_core.geometry.init import PerspectiveInit, refine_keypoints
    from miner_core.geometry.start import initialise_cameras
    from miner_core.metrics.cameras import rotation_errors

    keep, good_pts, W, fact, kp = inp["keep"], inp["good_pts"], inp["W"], inp["fact"], inp["keypoints"]
    row: dict[str, Any] = {}
    paper = initialise_cameras(fact, W, 128, 128)  # Eq. 4 from the orthographic factorization
    # the orthographic rotations are up to the depth reversal; perspective cameras are compared as
    # they are (a reflected set of perspective cameras is wrong, and the silhouettes show it)
    row["rotation_error_orthographic_deg"] = rotation_errors(fact.rotations(), views.R_gt[keep]).median_deg
    refined = initialise_cameras(fact, W, 128, 128, refine=True)
    row["rotation_error_keypoint_refined_deg"] = views.rot_err(refined.cameras, keep)
    # diagnostic: the keypoints' own optimum, refined from the true poses (assumed focal, depth
    # rescaled to keep each image's scale, no prior): how well these keypoints can fix rotations at all
    truth_init = PerspectiveInit(
        [_with_focal(views.cams[k], paper.cameras[0].K) for k in keep], _anchors(inst)[good_pts], np.zeros(len(keep))
    )
    from_truth = refine_keypoints(truth_init, W, fact.inliers, prior=0.0)
    row["rotation_error_keypoint_optimum_from_truth_deg"] = views.rot_err(from_truth.cameras, keep)
    row["rejected_entries"] = int(fact.rejected.sum())
    row["outliers_injected"] = int(kp.outlier[keep][:, good_pts].sum())
    return row, paper


def _start_figures(views: _GeometryViews, best: BestReconstruction, ms: list[Any]) -> dict[str, Any]:
    """Each start's race score and steps, and the F1 and loss of those the race did not stop."""
    row: dict[str, Any] = {}
    for name, run in best.runs.items():  # the starts the race stopped have a race score only
        row[f"race_{name}_start"] = round(best.race[name], 4)
        row[f"steps_{name}_start"] = best.steps[name]
        if name in best.losses:
            row[f"f1_{name}_start"] = views.f1_of(run, ms, True)
            row[f"loss_{name}_start"] = round(best.losses[name], 4)
    return row


def _pose_search_figures(
    views: _GeometryViews, inp: dict[str, Any], ms: list[Any]
) -> tuple[dict[str, Any], BestReconstruction]:
    """The pipeline's pose search, timed (the depth-reversal twin and the poses by silhouette coherence,
    bundle adjustment from both camera sets keeping the lower converged loss, one alternation): the twins,
    the selection, its starts and the kept reconstruction's F1 and rotation error."""
    from miner_core.geometry.upright import cheapest_twin
    from miner_core.recon.optimize import ReconConfig
    from miner_core.recon.pose_search import search_poses

    keep, fact = inp["keep"], inp["fact"]
    twins = inp["twin_pairs"]  # level cameras of both depth-reversal twins
    row: dict[str, Any] = {}
    t0 = time.perf_counter()
    found = search_poses(ms, inp["twins"], inp["W"], fact.inliers, ReconConfig())
    row["seconds_grid"] = round(time.perf_counter() - t0, 1)
    init, sel, best = found.init, found.selection, found.best
    by_cost = cheapest_twin(twins)
    row["twin_by_keypoint_cost"] = "reversed" if by_cost.reflected else "direct"
    row["twin_kept"] = "reversed" if init.reflected else "direct"
    row["twin_coherence"] = {k: round(v, 4) for k, v in found.coherence.items()}
    row["rotation_error_keypoint_cost_twin_deg"] = views.rot_err(by_cost.cameras, keep)
    row["rotation_error_factorization_deg"] = views.rot_err(init.cameras, keep)
    row["rotation_error_selected_deg"] = views.rot_err(sel.cameras, keep)
    row["coherence_keypoints"] = round(sel.coherence_before, 4)
    row["coherence_selected"] = round(sel.coherence_after, 4)
    row["views_changed"] = len(sel.changed)
    row["views_changed_reselection"] = [len(r.selection.changed) for r in found.rounds]
    row.update(_start_figures(views, best, ms))
    row["chosen_start"] = best.chosen
    row["f1_all"] = views.f1_of(best.result, ms, True)
    row["rotation_error_ba_deg"] = views.rot_err(best.result.cameras, keep)
    return row, best


def _ablation_figures(views: _GeometryViews, ms: list[Any], start: list[Camera], frozen: ReconConfig) -> dict[str, Any]:
    """The ablation from the chosen start: no camera adjusted (``frozen``), motion + translation (all is
    ``f1_all``)."""
    from miner_core.recon.optimize import ReconConfig, reconstruct

    return {
        "f1_none": views.f1_of(reconstruct(ms, start, frozen), ms, True),
        "f1_motion_translation": views.f1_of(reconstruct(ms, start, ReconConfig(optimize_focal=False)), ms, True),
    }


def _mlp_figures(views: _GeometryViews, ms: list[Any], start: list[Camera]) -> tuple[float, float]:
    """Seconds and F1 of the mlp backend from the chosen start."""
    from miner_core.recon.optimize import ReconConfig, reconstruct

    t0 = time.perf_counter()
    mres = reconstruct(ms, start, ReconConfig(backend="mlp"))
    mlp_seconds = round(time.perf_counter() - t0, 1)
    return mlp_seconds, views.f1_of(mres, ms, True)


def _geometry_row(scene: Scene, inst: Any, with_mlp: bool) -> tuple[dict[str, Any], float | None]:
    """One instance's row of the geometry bench, and the mlp backend's seconds when ``with_mlp``."""
    from miner_core.recon.optimize import ReconConfig, reconstruct

    views = _geometry_views(scene, inst)
    row: dict[str, Any] = {"instance": inst.id, "family": inst.family, "parts": len(inst.parts)}
    frozen = _frozen_cameras()
    row.update(_oracle_figures(views, frozen))
    inp = search_inputs(scene, inst)
    keep, good_pts = inp["keep"], inp["good_pts"]
    row.update({"views_factorized": len(keep), "points": int(good_pts.sum()), "visibility": inp["visibility"]})
    if "error" in inp:
        row["error"] = inp["error"]
        return row, None
    diagnostics, paper = _keypoint_diagnostics(views, inst, inp)
    row.update(diagnostics)
    ms = [views.masks[k] for k in keep]
    row["f1_paper_init"] = views.f1_of(reconstruct(ms, paper.cameras, ReconConfig()), ms, True)
    search, best = _pose_search_figures(views, inp, ms)
    row.update(search)
    row.update(_ablation_figures(views, ms, best.start_cameras, frozen))
    mlp_seconds: float | None = None
    if with_mlp:
        mlp_seconds, row["f1_all_mlp"] = _mlp_figures(views, ms, best.start_cameras)
    return row, mlp_seconds


def _mean_of(rows: list[dict[str, Any]], key: str) -> float | None:
    vals = [r[key] for r in rows if key in r]
    return float(np.mean(vals)) if vals else None


def _median_of(rows: list[dict[str, Any]], key: str) -> float | None:
    return float(np.median([r[key] for r in rows])) if rows else None


def _geometry_summary(rows: list[dict[str, Any]], mlp_seconds: float | None) -> dict[str, Any]:
    """The geometry bench's summary over the instances whose search ran (``f1_all`` in their row)."""
    ok = [r for r in rows if "f1_all" in r]

    def mean(key: str) -> float | None:
        return _mean_of(ok, key)

    oracle = mean("oracle_f1") or 0.0
    return {
        "oracle_f1": mean("oracle_f1"),
        "f1_gt_cameras": mean("f1_gt_cameras"),
        "f1_estimated": mean("f1_all"),
        "ratio_estimated_to_oracle": (mean("f1_all") or 0.0) / oracle if oracle else None,
        "rotation_error_factorization_median_deg": _median_of(ok, "rotation_error_factorization_deg"),
        "rotation_error_ba_median_deg": _median_of(ok, "rotation_error_ba_deg"),
        "rotation_error_orthographic_median_deg": _median_of(ok, "rotation_error_orthographic_deg"),
        "f1_estimated_keypoints_start": mean("f1_keypoints_start"),
        "f1_estimated_silhouette_start": mean("f1_silhouette_start"),
        "twins_reversed_by_coherence": sum(r["twin_kept"] != r["twin_by_keypoint_cost"] for r in ok),
        "rotation_error_keypoint_cost_twin_median_deg": _median_of(ok, "rotation_error_keypoint_cost_twin_deg"),
        "rotation_error_selected_median_deg": _median_of(ok, "rotation_error_selected_deg"),
        "f1_estimated_paper_init": mean("f1_paper_init"),
        "ratio_paper_init_to_oracle": (mean("f1_paper_init") or 0.0) / oracle if oracle else None,
        "rotation_error_keypoint_optimum_from_truth_median_deg": _median_of(
            ok, "rotation_error_keypoint_optimum_from_truth_deg"
        ),
        "rotation_error_keypoint_refined_median_deg": _median_of(ok, "rotation_error_keypoint_refined_deg"),
        "ablation_f1": {
            "none": mean("f1_none"),
            "motion_translation": mean("f1_motion_translation"),
            "all": mean("f1_all"),
        },
        "seconds_per_cluster": {"grid": mean("seconds_grid"), "mlp": mlp_seconds},
        "clusters_failed": len(rows) - len(ok),
        "peak_rss_mib": round(peak_rss_mib(), 1),
    }


def bench_geometry(n_instances: int = 6) -> dict[str, Any]:
    """The geometry core on a fixed world (12 views, 128 px): oracle hull F1; F1 with the true cameras;
    cameras factorized from corrupted oracle keypoints (2 px noise, 20 % drops on top of occlusion, 5 %
    outliers) and initialised level (``prior="upright"``, the pipeline's default), then the pipeline's pose
    search (:func:`~miner_core.recon.pose_search.search_poses`: the depth-reversal twin and each view's pose
    among its keypoint hypotheses by silhouette coherence, bundle adjustment from both camera sets keeping the
    lower converged loss, one alternation of selection and bundle adjustment); the ablation from the kept
    start: none / motion + translation / all; seconds per cluster include the whole search. Beside them the
    paper's Eq. 4 cameras (orthographic rotations, and the F1 after bundle adjustment from them); rotation
    errors (perspective cameras as they are, orthographic ones up to the depth reversal); seconds per
    cluster (grid; mlp on the first instance); peak memory."""
    rows: list[dict[str, Any]] = []
    mlp_seconds: float | None = None
    with tempfile.TemporaryDirectory() as tmp:
        scene = geometry_world(Path(tmp))
        chosen = geometry_instances(scene, n_instances)
        for inst in chosen:
            row, seconds = _geometry_row(scene, inst, with_mlp=mlp_seconds is None)
            if seconds is not None:
                mlp_seconds = seconds
            rows.append(row)
    return {
        "summary": _geometry_summary(rows, mlp_seconds),
        "instances": rows,
        "targets": {"rotation_error_factorization_median_deg": "<= 15", "ratio_estimated_to_oracle": ">= 0.9"},
    }
