"""Do the co-part keypoint cameras, or the silhouettes' likeness, know which views lie near each other? (issue 16,
a diagnosis; it changes no default)

The ladder's co-part starts are 60-70 degrees off (median), about what random level cameras give. This asks
whether anything of the views' arrangement survives in them, on worlds 601 and 602 (the ladder's
configuration at 96 px, 6 true clusters x 10 views each; not the ladder's held-out seeds):

1. **The keypoint cameras' view-pair angles.** For every pair of a cluster's views, the angle between their
   true rotations and between their start's (``start_from_keypoints``: co-part keypoints of the backbone, the
   factorization, the twin the keypoints prefer). The angle of a pair does not depend on the frame or on the
   depth-reversal twin, so no alignment is needed. Reported per cluster: Spearman's rank correlation of the
   two sets of angles, and their medians (the true views lie 80-110 degrees apart, median).
2. **Ordering the views by their silhouettes' likeness.** Each mask cropped to its box, padded square and
   resized to 32 x 32; the pairs' distance 1 - IoU; a Gaussian kernel (its width the median distance), and the
   spectral seriation of it (the normalised Laplacian's Fiedler vector, ranks spread over [-90, 90] degrees of
   azimuth: a path from one side view through the front to the other) and its circular form (the angle of
   the first two non-trivial eigenvectors, 360 degrees). The visual hull (64^3, every view) from level
   cameras at those azimuths, each at its true distance and focal and the band's mid elevation (27.5
   degrees), is scored by F1@0.05 after alignment, beside the hull from the true cameras, the true azimuths
   at the mid elevation, the true azimuths folded front to back (az -> 180 - az, which a bilaterally
   symmetric object's silhouettes cannot tell apart when seen level), and random azimuths.

Writes ``benchmarks/profiles/view-order.md`` and ``.json``.
It opens each cluster with :func:`keypoint_consistency.copart_start` (the sibling profile).
Run: ``.venv/bin/python benchmarks/profiles/view_order.py`` (about 10 minutes on 2 cores).
"""

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from keypoint_consistency import copart_start  # the sibling profile: run from this folder's scripts
from scipy.stats import spearmanr

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import LADDER_BACKBONES, _scored, ladder_world
from miner_core.evaluation.oracle import visual_hull
from miner_core.features.backbones import resolve_backbone
from miner_core.geometry.cameras import Camera, look_at, rotation_angle_deg
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.settings import get_settings

SEEDS = (601, 602)
SIZE = 96
MID_ELEVATION = 27.5  # the middle of SynthConfig.elevation_deg (5, 50)
torch.set_num_threads(2)


def pair_angles(Rs: list[np.ndarray]) -> np.ndarray:
    """(n (n - 1) / 2,) degrees between every pair of world-to-camera rotations."""
    n = len(Rs)
    return np.array([rotation_angle_deg(Rs[j] @ Rs[i].T, np.eye(3)) for i in range(n) for j in range(i + 1, n)])


def square_silhouette(m: np.ndarray, n: int = 32) -> np.ndarray:
    """The mask cropped to its box, padded square (centred) and resized to ``n`` x ``n``."""
    ys, xs = np.nonzero(m)
    c = m[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1].astype(np.uint8)
    h, w = c.shape
    s = max(h, w)
    pad = np.zeros((s, s), np.uint8)
    pad[(s - h) // 2 : (s - h) // 2 + h, (s - w) // 2 : (s - w) // 2 + w] = c
    return np.asarray(cv2.resize(pad * 255, (n, n), interpolation=cv2.INTER_AREA) > 127)


def seriation(masks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """(path azimuths in [-90, 90], circular azimuths in [-180, 180]) of the views, degrees (docstring, 2)."""
    S = [square_silhouette(m) for m in masks]
    n = len(S)
    D = np.array([[1 - (S[i] & S[j]).sum() / max((S[i] | S[j]).sum(), 1) for j in range(n)] for i in range(n)])
    K = np.exp(-((D / np.median(D[np.triu_indices(n, 1)])) ** 2))
    np.fill_diagonal(K, 0)
    d = K.sum(1)
    _, V = np.linalg.eigh(np.eye(n) - K / np.sqrt(np.outer(d, d)))
    rank = np.argsort(np.argsort(V[:, 1] / np.sqrt(d)))
    return -90 + 180 * (rank + 0.5) / n, np.degrees(np.arctan2(V[:, 2], V[:, 1]))


def azimuth_elevation(c: Camera) -> tuple[float, float]:
    """Degrees of the camera centre about the world's y axis (0 on +z) and above the horizon."""
    C = c.center
    return float(np.degrees(np.arctan2(C[0], C[2]))), float(np.degrees(np.arcsin(C[1] / np.linalg.norm(C))))


def level_cameras(az: np.ndarray, el: np.ndarray, truth: list[Camera]) -> list[Camera]:
    """Cameras at azimuths ``az`` and elevations ``el`` (degrees) looking at the origin, each at its true
    camera's distance with its intrinsics."""
    out = []
    for a, e, c in zip(np.radians(az), np.radians(el), truth, strict=True):
        eye = np.linalg.norm(c.center) * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])
        R, t = look_at(eye, np.zeros(3))
        out.append(Camera(R=R, t=t, K=c.K, width=c.width, height=c.height))
    return out


def hull_f1(masks: list[np.ndarray], cams: list[Camera], gt: Any) -> float:
    return round(_scored(visual_hull(masks, cams, resolution=64).to_mesh(), gt)["f1"], 4)


def silhouette_row(scene: Any, inst: Any) -> dict[str, Any]:
    ims = scene.images_of(inst.id)
    masks = [read_mask(scene.path(i.mask)) for i in ims]
    truth = [scene.camera(i) for i in ims]
    gt = load_mesh(scene.path(inst.mesh))
    az, el = np.array([azimuth_elevation(c) for c in truth]).T
    mid = np.full(len(ims), MID_ELEVATION)
    path, circle = seriation(masks)
    random_az = np.random.default_rng(0).uniform(-180, 180, len(ims))
    folded = np.where(np.abs((az + 180) % 360 - 180) > 90, 180 - az, az)
    rank_folded = np.argsort(np.argsort((folded + 180) % 360 - 180))
    return {
        "truth": hull_f1(masks, truth, gt),
        "true_azimuth_mid_elevation": hull_f1(masks, level_cameras(az, mid, truth), gt),
        "true_azimuth_folded": hull_f1(masks, level_cameras(folded, el, truth), gt),
        "seriation_path": hull_f1(masks, level_cameras(path, mid, truth), gt),
        "seriation_circle": hull_f1(masks, level_cameras(circle, mid, truth), gt),
        "random_azimuth": hull_f1(masks, level_cameras(random_az, mid, truth), gt),
        "path_rank_vs_folded_truth": round(float(spearmanr(path, rank_folded).statistic), 3),
    }


def keypoint_row(scene: Any, inst: Any, bb: Any, folder: Path) -> dict[str, Any]:
    try:
        _, _, st, ims = copart_start(scene, inst, bb, folder)
    except Exception as e:  # too few keypoints: recorded
        return {"error": str(e)[:80]}
    true = pair_angles([scene.camera(i).R for i in ims])
    est = pair_angles([c.R for c in st.keypoint_twin.cameras])
    return {"views": len(ims), "spearman": round(float(spearmanr(true, est).statistic), 3),
            "true_median_deg": round(float(np.median(true)), 1),
            "start_median_deg": round(float(np.median(est)), 1)}  # fmt: skip


def main() -> None:
    t0 = time.time()
    settings = get_settings()
    bbs = {n: resolve_backbone(n, None, settings.weights_dir, "cpu", strict=True).backbone for n in LADDER_BACKBONES}
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in SEEDS:
            scene = ladder_world(Path(tmp) / f"w{seed}", seed, SIZE)
            for inst in scene.truth.instances:
                row: dict[str, Any] = {"world": seed, "instance": inst.id, "family": inst.family,
                                       "hull_f1": silhouette_row(scene, inst)}  # fmt: skip
                for name, bb in bbs.items():
                    row[name] = keypoint_row(scene, inst, bb, Path(tmp) / f"c{seed}-{inst.id}-{name}")
                rows.append(row)
                print(row, flush=True)
    summary: dict[str, Any] = {
        ("mean " if k.startswith("path_rank") else "hull F1 mean, ") + k: round(
            float(np.mean([r["hull_f1"][k] for r in rows])), 3
        )
        for k in rows[0]["hull_f1"]
    }
    for name in bbs:
        ok = [r[name] for r in rows if "error" not in r[name]]
        summary[f"{name}: clusters started"] = len(ok)
        for key, label in (("spearman", "Spearman of the pair angles, median"),
                           ("start_median_deg", "start's pair angle, median of the medians (deg)"),
                           ("true_median_deg", "true pair angle, median of the medians (deg)")):  # fmt: skip
            summary[f"{name}: {label}"] = round(float(np.median([o[key] for o in ok])), 3)
    res = {"machine": machine_info(), "seconds": round(time.time() - t0), "summary": summary, "rows": rows}
    md = ["| figure | value |", "| --- | --- |", *[f"| {k} | {v} |" for k, v in summary.items()], "",
          "| world | cluster | hull F1: truth / true azimuth, mid elevation / folded / seriation path / circle / "
          "random; path rank vs folded truth | " + " | ".join(f"{n}: Spearman (pair angle medians: true, start)"
                                                              for n in bbs) + " |",
          "| --- | --- | --- |" + " --- |" * len(bbs)]  # fmt: skip
    for r in rows:
        h = r["hull_f1"]
        cells = [f"{h['truth']} / {h['true_azimuth_mid_elevation']} / {h['true_azimuth_folded']} / "
                 f"{h['seriation_path']} / {h['seriation_circle']} / {h['random_azimuth']}; "
                 f"{h['path_rank_vs_folded_truth']}"]  # fmt: skip
        for n in bbs:
            k = r[n]
            cells.append(k["error"] if "error" in k else
                         f"{k['spearman']} ({k['true_median_deg']}, {k['start_median_deg']} deg)")  # fmt: skip
        md.append(f"| {r['world']} | {r['instance']} {r['family']} | " + " | ".join(cells) + " |")
    title = "What the co-part starts and the silhouettes know of the views' arrangement (issue 16)"
    write_profile("view-order", res, title, f"method in its docstring; worlds {SEEDS[0]} and {SEEDS[1]} at {SIZE} px",
                  md)  # fmt: skip
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
