"""The ladder's rung 4 with the truth's translations put in: are the pipeline's camera centres what its meshes
lose? (issue 16, a diagnosis; it changes no default)

``vote_rung.py`` found that silhouette cameras reach 0.77 of the oracle hull with the true translations and
0.55 with translations read from the silhouettes. Here the pipeline's own cameras are measured: on the
ladder's held-out worlds (501 and 502 at 96 px, the true clusters, the world's masks), the rung-4 start
(co-part keypoints from :data:`BACKBONE`, :func:`~miner_core.recon.cluster_reconstruction.start_cluster`
with the pipeline's defaults), then four bundle adjustments, each meshed and scored as the ladder scores its
rungs (F1@0.05 after CPD alignment):

* ``pipeline``: the pose search as the pipeline runs it (:func:`~miner_core.recon.pose_search.search_poses`:
  the coherence-kept twin, its keypoint and silhouette-selected cameras raced, one reselection);
* ``selected``: one bundle adjustment (:func:`~miner_core.recon.optimize.reconstruct`, default
  configuration) from the search's silhouette-selected cameras (the control for the next two);
* ``selected+true_t``: the same rotations and focal, each view's translation the truth's (the object centre
  in that camera; the synthetic world's origin is the object's centre) scaled so that the median depth is the
  selected cameras';
* ``selected+true_t+true_K``: also the truth's intrinsics.

How far off each camera set's translations are, independently of the world frame the estimate chose: the point
``X*`` of the estimate's world whose projections best meet the truth's object centre in every view (linear
triangulation), then per view the pixel distance between them as a share of the silhouette's box diagonal
(``centre_px``) and the depth of ``X*`` over the views' median against the truth's (``depth``: the median
absolute log ratio, in percent), and the estimated focal over the truth's (``focal``); beside them the same
for the keypoint start's two twins and for the translations read from the silhouettes alone
(``consensus_anneal.silhouette_translations``: the box centre's ray, the depth inversely proportional to the
box's height).
Writes ``benchmarks/profiles/translation-rung.md`` and ``.json`` (``translation-rung-dinov2`` for DINOv2).
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/translation_rung.py`` (``BACKBONE`` env, default
the weights-free stand-in ``silhouette``).
"""

import json
import multiprocessing as mp
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from consensus_anneal import silhouette_translations

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import _cluster_folder, _rotation_error, _scored, ladder_world
from miner_core.errors import ShapeMinerError
from miner_core.features.backbones import resolve_backbone
from miner_core.geometry.cameras import Camera
from miner_core.io.meshes import load_mesh
from miner_core.recon.cluster_reconstruction import ClusterSource, StartOptions, start_cluster
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct
from miner_core.recon.pose_search import search_poses
from miner_core.recon.score import reprojection_error
from miner_core.settings import get_settings

SEEDS = (501, 502)
SIZE = 96
BACKBONE = os.environ.get("BACKBONE", "silhouette")
RUNGS = ("pipeline", "selected", "selected+true_t", "selected+true_t+true_K")
SUFFIX = "" if BACKBONE == "silhouette" else f"-{BACKBONE.split('_')[0]}"


def triangulate(cams: list[Camera], uv: np.ndarray) -> np.ndarray:
    """(3,) the world point whose projections under ``cams`` best meet the pixels ``uv`` (V, 2) (linear DLT)."""
    rows = []
    for c, (u, v) in zip(cams, uv, strict=True):
        P = c.K @ np.hstack([c.R, c.t[:, None]])
        rows += [u * P[2] - P[0], v * P[2] - P[1]]
    X = np.linalg.svd(np.array(rows))[2][-1]
    return np.asarray(X[:3] / X[3])


def centre_errors(cams: list[Camera], truth: list[Camera], masks: list[np.ndarray]) -> dict[str, float]:
    """How far ``cams``' translations are from ``truth``'s, independent of the world frame (module docstring)."""
    uv_true = np.array([(c.K @ c.t)[:2] / c.t[2] for c in truth])
    X = triangulate(cams, uv_true)
    proj = np.array([c.project(X[None]).uv[0] for c in cams])
    diag = []
    for m in masks:
        ys, xs = np.nonzero(m)
        diag.append(float(np.hypot(np.ptp(xs) + 1, np.ptp(ys) + 1)) if len(xs) else float(m.shape[0]))
    z_est = np.array([(c.R @ X + c.t)[2] for c in cams])
    z_true = np.array([c.t[2] for c in truth])
    if np.any(z_est <= 0):
        depth = float("inf")
    else:
        depth = float(np.median(np.abs(np.log(z_est / np.median(z_est)) - np.log(z_true / np.median(z_true)))))
    focal = np.median([c.K[0, 0] / g.K[0, 0] for c, g in zip(cams, truth, strict=True)])
    return {"centre_px": round(float(np.median(np.linalg.norm(proj - uv_true, axis=1) / diag)), 4),
            "depth_pct": round(100 * depth, 1), "focal": round(float(focal), 3)}  # fmt: skip


def with_truth(cams: list[Camera], truth: list[Camera], intrinsics: bool) -> list[Camera]:
    """``cams``' rotations with ``truth``'s translations scaled to ``cams``' median depth (and ``truth``'s K)."""
    s = float(np.median([c.t[2] for c in cams]) / np.median([g.t[2] for g in truth]))
    return [Camera(R=c.R, t=s * g.t, K=g.K if intrinsics else c.K, width=c.width, height=c.height)
            for c, g in zip(cams, truth, strict=True)]  # fmt: skip


def scored(res: Any, masks: list[np.ndarray], truth: list[Camera], gt: Any, start: list[Camera]) -> dict[str, Any]:
    """A bundle adjustment's mesh scored, with its start's and end's camera errors."""
    fm = extract_mesh(res.field, masks, res.cameras)
    loss = reprojection_error(res.field, masks, res.cameras, fm.ious).cluster_loss
    end = list(res.cameras)
    row = _scored(fm.mesh, gt, loss=round(float(loss), 4), start_deg=round(_rotation_error(start, truth), 1),
                  end_deg=round(_rotation_error(end, truth), 1), start_t=centre_errors(start, truth, masks),
                  end_t=centre_errors(end, truth, masks))  # fmt: skip
    row.pop("mesh", None)
    return row


@dataclass(frozen=True)
class Started:
    """A true cluster started as rung 4 starts it: its images' stems, masks, true cameras and mesh, and the
    keypoint start (twins, keypoints, factorization) with the bundle-adjustment settings it chose."""

    stems: list[str]
    masks: list[np.ndarray]
    truth: list[Camera]
    gt: Any
    start: Any
    cfg: ReconConfig


def start_instance(scene: Any, inst: Any, backbone: Any, tmp: Path) -> tuple[dict[str, Any], Started | None]:
    """The row's head (instance, family, texture; ``error`` where the start fails) and the started cluster."""
    ims = scene.images_of(inst.id)
    row: dict[str, Any] = {"instance": inst.id, "family": inst.family, "texture": inst.texture_mode}
    images = _cluster_folder(scene, [Path(i.file).name for i in ims], tmp / f"c{inst.id}")
    try:
        inputs, frame, start, cfg = start_cluster(ClusterSource(images, images.parent / "masks", None, None),
                                                  StartOptions(ReconConfig(), 5.0, "upright", True, 160),
                                                  backbone, "copart", [])  # fmt: skip
    except ShapeMinerError as e:
        return {**row, "error": str(e)[:120]}, None
    assert start.twins is not None and start.fact is not None and start.W is not None
    truth_by = {Path(i.file).stem: scene.camera(i) for i in ims}
    truth = [truth_by[s] for s in inputs.stems]
    row["views"] = len(truth)
    return row, Started(list(inputs.stems), list(frame.masks), truth, load_mesh(scene.path(inst.mesh)), start, cfg)


def instance_row(scene: Any, inst: Any, backbone: Any, tmp: Path) -> dict[str, Any]:
    row, c = start_instance(scene, inst, backbone, tmp)
    if c is None:
        return row
    masks, truth, gt, start, cfg = c.masks, c.truth, c.gt, c.start, c.cfg
    row["silhouette_box_t"] = centre_errors(silhouette_translations(truth, masks), truth, masks)
    row["twins_t"] = {("reversed" if tw.reflected else "direct"): centre_errors(tw.cameras, truth, masks)
                      for tw in start.twins}  # fmt: skip
    found = search_poses(masks, start.twins, start.W, start.fact.inliers, cfg, names=c.stems)
    row["pipeline"] = scored(found.best.result, masks, truth, gt, list(found.init.cameras))
    sel = list(found.selection.cameras)
    for name, cams in (("selected", sel), ("selected+true_t", with_truth(sel, truth, False)),
                       ("selected+true_t+true_K", with_truth(sel, truth, True))):  # fmt: skip
        row[name] = scored(reconstruct(masks, cams, cfg), masks, truth, gt, cams)
    return row


def world_rows(
    seed: int,
    backbone_name: str = BACKBONE,
    size: int = SIZE,
    row_of: Callable[..., dict[str, Any]] = instance_row,
    shown: Callable[[dict[str, Any]], Any] = lambda r: r,
) -> list[dict[str, Any]]:
    """``row_of(scene, instance, backbone, tmp)`` for every instance of the ladder world ``seed`` at ``size``
    px, each printed as ``shown(row)`` when it is done."""
    torch.set_num_threads(1)
    backbone = resolve_backbone(backbone_name, None, get_settings().weights_dir, "cpu", strict=True).backbone
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = ladder_world(Path(tmp) / "w", seed, size)
        for inst in scene.truth.instances:
            t0 = time.perf_counter()
            row = {**row_of(scene, inst, backbone, Path(tmp)), "seed": seed}
            row["seconds"] = round(time.perf_counter() - t0, 1)
            print(shown(row), flush=True)
            rows.append(row)
    return rows


def summary(rows: list[dict[str, Any]], oracle: dict[tuple[int, int], float]) -> dict[str, Any]:
    ok = [r for r in rows if "pipeline" in r]
    out: dict[str, Any] = {"shapes": len(rows), "started": len(ok)}
    for name in RUNGS:
        f1 = [r[name]["f1"] or 0.0 for r in ok]
        out[name] = {"f1_mean": round(float(np.mean(f1)), 4),
                     "ratio_to_oracle_mean": round(float(np.mean([f / oracle[(r["seed"], r["instance"])]
                                                                  for f, r in zip(f1, ok, strict=True)])), 4),
                     "end_deg_median": float(np.median([r[name]["end_deg"] for r in ok])),
                     "start_centre_px_median": float(np.median([r[name]["start_t"]["centre_px"] for r in ok])),
                     "start_depth_pct_median": float(np.median([r[name]["start_t"]["depth_pct"] for r in ok])),
                     "end_centre_px_median": float(np.median([r[name]["end_t"]["centre_px"] for r in ok])),
                     "end_depth_pct_median": float(np.median([r[name]["end_t"]["depth_pct"] for r in ok])),
                     "end_focal_median": float(np.median([r[name]["end_t"]["focal"] for r in ok]))}  # fmt: skip
    for key in ("silhouette_box_t", "twins_t"):
        errs = [e for r in ok for e in ([r[key]] if key == "silhouette_box_t" else r[key].values())]
        out[f"{key} centre_px_median"] = float(np.median([e["centre_px"] for e in errs]))
        out[f"{key} depth_pct_median"] = float(np.median([e["depth_pct"] for e in errs]))
    # every shape scores 0 where the rung-4 start fails, as the ladder counts it
    out["all_shapes_pipeline_ratio_to_oracle"] = round(float(np.mean(
        [(r["pipeline"]["f1"] or 0.0) / oracle[(r["seed"], r["instance"])] if "pipeline" in r else 0.0
         for r in rows])), 4)  # fmt: skip
    return out


def table(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| world | cluster | views | " + " | ".join(f"{n}: F1 (deg; centre, depth %)" for n in RUNGS) + " |",
             "| --- | --- | --- | " + " | ".join("---" for _ in RUNGS) + " |"]  # fmt: skip
    for r in rows:
        head = f"| {r['seed']} | {r['instance']} {r['family']} ({r['texture']}) | "
        if "pipeline" not in r:
            lines.append(head + f"- | failed: {r['error'][:70]} |" + " |" * (len(RUNGS) - 1))
            continue
        cells = [f"{r[n]['f1'] or 0:.3f} ({r[n]['end_deg']:.0f}; {r[n]['end_t']['centre_px']:.3f}, "
                 f"{r[n]['end_t']['depth_pct']:.0f})" for n in RUNGS]  # fmt: skip
        lines.append(head + f"{r['views']} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(2) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    ladder = json.loads(Path("benchmarks/ladder.json").read_text())["rungs_per_shape"]
    oracle = {(r["seed"], r["instance"]): r["oracle"]["f1"] for r in ladder if r["px"] == SIZE}
    s = summary(rows, oracle)
    res = {"machine": machine_info(), "seconds": round(time.perf_counter() - t0), "backbone": BACKBONE,
           "summary": s, "rows": rows}  # fmt: skip
    body = ["| rung | " + " | ".join(k.replace("_", " ") for k in s["pipeline"]) + " |",
            "| --- | " + " | ".join("---" for _ in s["pipeline"]) + " |"]  # fmt: skip
    body += [f"| {n} | " + " | ".join(f"{v:g}" for v in s[n].values()) + " |" for n in RUNGS]
    body += ["", f"Shapes {s['shapes']}, started {s['started']}; the pipeline's mean ratio to the oracle over every "
             f"shape (0 where the start fails) {s['all_shapes_pipeline_ratio_to_oracle']}. The starts' translations "
             f"(medians over the started shapes): the keypoint twins' centre {s['twins_t centre_px_median']:g}, depth "
             f"{s['twins_t depth_pct_median']:g} %; read from the silhouettes' boxes centre "
             f"{s['silhouette_box_t centre_px_median']:g}, depth {s['silhouette_box_t depth_pct_median']:g} %.", "",
             "Per shape, after each bundle adjustment: F1, median rotation error (degrees), the centre's median "
             "offset (share of the silhouette's box diagonal) and the median relative depth error (%).", "",
             *table(rows)]  # fmt: skip
    write_profile(
        f"translation-rung{SUFFIX}",
        res,
        f"Rung 4 with the true translations put in ({BACKBONE}; issue 16)",
        "method in its docstring; worlds 501 and 502 at 96 px, the ladder's",
        body,
        f"BACKBONE={BACKBONE} OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/translation_rung.py",
    )
    print(json.dumps(s, indent=1))


if __name__ == "__main__":
    main()
