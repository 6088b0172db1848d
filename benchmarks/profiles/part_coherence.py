"""Do the co-part segments tell the true cameras from the pose search's choice? (issue 16, a diagnosis)

The pose search picks, among each view's keypoint hypotheses, the cameras of the highest silhouette coherence;
on the ladder's worlds it picks cameras 50-80 degrees off. If the silhouettes cannot tell those from the
truth, another cue must. The co-part segmentation labels the object's surface, so the question is whether
those labels are consistent between views under the true cameras and not under the wrong ones.

Part-label coherence of a set of cameras: the voxel hull of the silhouettes (48^3 voxels over the cube of 1.3
object radii, silhouettes dilated by 3 px) is projected into each view; a voxel is seen by a view when it lies
within 1.5 voxels of the front-most voxel at its pixel, and takes that pixel's co-part label (labels of the
DINOv2-initialised backbone's part segments, each mask pixel given its nearest grid cell's). The score is the
mean over voxels seen by 2 or more views of the share of agreeing view pairs (1: every view gives a voxel the
same part). Beside it, the silhouette coherence that the pose search maximises
(:class:`~miner_core.recon.coherence.SilhouetteCoherence` at its default tolerance). Compared: the true
cameras, and for each depth-reversal twin the keypoint cameras and the coherence selection. Worlds 601 and
602 (the ladder's configuration, 128 px; not the ladder's seeds).
Writes ``benchmarks/profiles/part-coherence.md`` and ``.json``.
It opens each cluster with :func:`keypoint_consistency.copart_start` (the sibling profile).
Run: ``.venv/bin/python benchmarks/profiles/part_coherence.py`` (about 14 minutes on 2 cores).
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
from scipy.spatial import cKDTree

from miner_core.bench.common import machine_info
from miner_core.bench.ladder import ladder_world
from miner_core.features.backbones import resolve_backbone
from miner_core.features.copart import CopartConfig, copart_segments, fitting_stride
from miner_core.features.dense import object_features
from miner_core.features.grid import cell_centres
from miner_core.geometry.cameras import Camera
from miner_core.io.images import read_rgb
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.coherence import SilhouetteCoherence, carving_tolerance_px, select_poses
from miner_core.recon.optimize import object_radius
from miner_core.settings import get_settings

SEEDS = (601, 602)
SIZE = 128
torch.set_num_threads(2)


def label_images(bb: Any, imgs: list[np.ndarray], masks: list[np.ndarray]) -> list[np.ndarray]:
    """(H, W) co-part label per mask pixel (-1 elsewhere) of each image."""
    cfg = CopartConfig()
    patch = bb.patch_size
    stride = fitting_stride(cfg.stride or patch, patch, bb.image_size)
    dense = object_features(imgs, bb, masks, cfg.layer, cfg.facet, stride, True, cfg.crop_margin, batch_size=8)
    assert dense.saliency is not None
    res = copart_segments(dense.features, dense.saliency, patch, stride, cfg)
    _, h, w = res.segments.shape
    rr, cc = np.mgrid[0:h, 0:w]
    uv = np.stack([cell_centres(cc.ravel(), patch, stride), cell_centres(rr.ravel(), patch, stride)], 1)
    out = []
    for i, m in enumerate(masks):
        ys, xs = np.nonzero(m)
        _, j = cKDTree(dense.to_original(i, uv)).query(np.stack([xs, ys], 1))
        lab = np.full(m.shape, -1)
        lab[ys, xs] = res.segments[i].ravel()[j]
        out.append(lab)
    return out


def part_coherence(masks: list[np.ndarray], labels: list[np.ndarray], cams: list[Camera], res: int = 48,
                   tol: int = 3) -> float:  # fmt: skip
    """The score of the module docstring."""
    B = 1.3 * object_radius(masks, cams)
    ax = (np.arange(res) + 0.5) / res * 2 * B - B
    P = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    keep = np.ones(len(P), bool)
    proj = []
    for m, c in zip(masks, cams, strict=True):
        x = P @ c.R.T + c.t
        z = x[:, 2]
        u = np.rint(x[:, 0] / z * c.K[0, 0] + c.K[0, 2]).astype(int)
        v = np.rint(x[:, 1] / z * c.K[1, 1] + c.K[1, 2]).astype(int)
        H, W = m.shape
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H) & (z > 0)
        dil = cv2.dilate(m.astype(np.uint8), np.ones((2 * tol + 1, 2 * tol + 1), np.uint8)) > 0
        keep &= ~ok | dil[np.clip(v, 0, H - 1), np.clip(u, 0, W - 1)]
        proj.append((u, v, z, ok))
    idx = np.nonzero(keep)[0]
    votes: dict[int, list[int]] = {}
    for (u, v, z, ok), lab in zip(proj, labels, strict=True):
        s = idx[ok[idx]]
        pix = v[s] * lab.shape[1] + u[s]
        front = np.full(lab.size, np.inf)
        np.minimum.at(front, pix, z[s])
        seen = z[s] <= front[pix] + 1.5 * (2 * B / res)
        for vx, lb in zip(s[seen], lab.ravel()[pix[seen]], strict=True):
            if lb >= 0:
                votes.setdefault(int(vx), []).append(int(lb))
    agree = []
    for lbs in votes.values():
        if len(lbs) >= 2:
            n, c = len(lbs), np.bincount(lbs)
            agree.append(float((c * (c - 1)).sum()) / (n * (n - 1)))
    return float(np.mean(agree)) if agree else float("nan")


def cluster_row(scene: Any, inst: Any, bb: Any, folder: Path) -> dict[str, Any]:
    try:
        _, frame, st, ims = copart_start(scene, inst, bb, folder)
    except Exception as e:  # too few keypoints: recorded
        return {"error": str(e)}
    imgs = [read_rgb(scene.root / "images" / Path(i.file).name) for i in ims]
    labels = label_images(bb, imgs, frame.masks)
    truth = [scene.camera(i) for i in ims]
    tol = carving_tolerance_px(frame.masks, 0.03)  # select_poses' default tolerance
    silhouette_truth = SilhouetteCoherence(frame.masks, truth, tolerance_px=tol).score()
    row: dict[str, Any] = {"truth": round(part_coherence(frame.masks, labels, truth), 3),
                           "truth_silhouette_coherence": round(silhouette_truth, 3), "twins": []}  # fmt: skip
    for tw in st.twins:
        sel = select_poses(frame.masks, tw, st.W, st.fact.inliers)
        err = rotation_errors(np.stack([c.R for c in sel.cameras]), np.stack([c.R for c in truth]),
                              allow_reflection=False, robust=True).median_deg  # fmt: skip
        start = part_coherence(frame.masks, labels, tw.cameras)
        row["twins"].append({"reflected": tw.reflected, "start": round(start, 3),
                             "selected": round(part_coherence(frame.masks, labels, sel.cameras), 3),
                             "selected_rotation_error_deg": round(err, 1),
                             "selected_silhouette_coherence": round(sel.coherence_after, 3)})  # fmt: skip
    return row


def main() -> None:
    bb = resolve_backbone("dinov2_vits14_focus", None, get_settings().weights_dir, "cpu", strict=True).backbone
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for seed in SEEDS:
            scene = ladder_world(tmp / f"w-{seed}", seed, SIZE)
            for inst in scene.truth.instances:
                r = {"seed": seed, "instance": inst.id, "family": inst.family,
                     **cluster_row(scene, inst, bb, tmp / f"c-{seed}-{inst.id}")}  # fmt: skip
                print(r, flush=True)
                rows.append(r)
    ok = [r for r in rows if "error" not in r]
    best_wrong = [max(t["selected"] for t in r["twins"]) for r in ok]
    summary = {"clusters": len(ok), "failed": len(rows) - len(ok),
               "truth_above_every_selection": sum(r["truth"] > b for r, b in zip(ok, best_wrong, strict=True)),
               "truth_median": float(np.median([r["truth"] for r in ok])),
               "best_selection_median": float(np.median(best_wrong))}  # fmt: skip
    info = machine_info()
    out = {"machine": info, "wall_seconds": round(time.perf_counter() - t0, 1), "summary": summary, "rows": rows}
    Path("benchmarks/profiles/part-coherence.json").write_text(json.dumps(out, indent=1))
    lines = ["# Part-label coherence: the true cameras against the pose search's choice (issue 16)", "",
             f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, no GPU. "
             "Command: `.venv/bin/python benchmarks/profiles/part_coherence.py` (method in its docstring; "
             f"worlds 601 and 602 at {SIZE} px, DINOv2-initialised backbone).", "",
             "| world | cluster | truth (its silhouette coherence) | each twin: start / selected "
             "(the selection's rotation error; its silhouette coherence) |",
             "| --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | failed: {r['error'][:60]} | |")
            continue
        tw = "; ".join(f"{t['start']} / {t['selected']} ({t['selected_rotation_error_deg']} deg; "
                       f"{t['selected_silhouette_coherence']})" for t in r["twins"])  # fmt: skip
        truth = f"{r['truth']} ({r['truth_silhouette_coherence']})"
        lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | {truth} | {tw} |")
    lines += ["", f"Summary: {summary}"]
    Path("benchmarks/profiles/part-coherence.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
