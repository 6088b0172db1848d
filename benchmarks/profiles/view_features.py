"""Do the backbone's features know which views of a shape lie near each other? (issue 16, a diagnosis; it
changes no default)

Every camera source tried so far starts 60-70 degrees off, as random level cameras do, and their view-pair
angles hold no trace of the true ones (``view-order.md``: Spearman 0.03 and -0.01). A ViT's features change
with the viewpoint; if two views' feature distance grows with the angle between them, the views could be
ordered (and the cameras started) from appearance alone. Measured on fresh worlds 903 and 904 (the ladder's
configuration, 6 true clusters x 10 views each; seeds nothing else uses), with the default backbone, for
every pair of a cluster's views:

* the true angle between their rotations, and the angle to the mirror view (``F R_j M``, ``M`` the reflection
  about the world's x = 0 plane and ``F = diag(-1, 1, 1)``: the camera that sees view j's image flipped left to
  right, if the shape is symmetric about that plane);
* four distances: the CLS embedding's cosine distance (the masked image, no augmentation); the *aligned grid*
  distance (the dense features of each view's object crop, L2-normalised per cell, the mean cosine distance
  of the cells inside both masks: where a part lies in the crop, and what it looks like); the same against
  view j flipped left to right (compared with the mirror angle); and the silhouettes' 1 - IoU (32 x 32 box
  crops, as ``view-order.md``), the baseline.

Reported per cluster: Spearman's correlation of each distance with the true angle, and the true angle to
each view's nearest view by that distance (the median over views), beside the true nearest view's angle and
a random view's. A distance that orders the views gives a high correlation and nearest views close to the
true nearest.

Writes ``benchmarks/profiles/view-features.md`` and ``.json``.
Run: ``PYTHONPATH=. .venv/bin/python benchmarks/profiles/view_features.py`` (about 5 minutes on 2 cores).
"""

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import spearmanr
from view_order import pair_angles, square_silhouette  # the sibling profile: run from this folder's scripts

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import ladder_world
from miner_core.features.backbones import resolve_backbone
from miner_core.features.copart import CopartConfig, fitting_stride
from miner_core.features.dense import object_features
from miner_core.features.embed import embed_arrays
from miner_core.io.images import read_image, read_mask
from miner_core.settings import get_settings

SEEDS = (903, 904)
SIZES = (96, 128)
MIRROR = np.diag([-1.0, 1.0, 1.0])
torch.set_num_threads(2)


def square(v: np.ndarray, n: int) -> np.ndarray:
    """(n (n - 1) / 2,) pair values -> the symmetric (n, n) matrix (zero diagonal)."""
    out = np.zeros((n, n))
    out[np.triu_indices(n, 1)] = v
    return out + out.T


def grid_distance(fa: np.ndarray, ma: np.ndarray, fb: np.ndarray, mb: np.ndarray) -> float:
    """Mean cosine distance of (h, w, C) unit descriptors over the cells inside both (h, w) masks (1 when none)."""
    both = ma & mb
    if not both.any():
        return 1.0
    return float(1.0 - (fa[both] * fb[both]).sum(-1).mean())


def cell_masks(dense: Any) -> list[np.ndarray]:
    """Each view's (h, w) cells whose centre lies inside its model-input mask."""
    h, w = dense.features.shape[1:3]
    c = (np.arange(h) * dense.stride + dense.patch / 2).astype(int)
    return [np.asarray(m)[np.ix_(c, c[:w])] for m in dense.masks]


def distances(ims: list[np.ndarray], masks: list[np.ndarray], bb: Any) -> dict[str, np.ndarray]:
    """(n, n) distance matrices of a cluster's views (module docstring)."""
    n = len(ims)
    cls = embed_arrays(ims, bb, augmentations=0, masks=masks)
    cls = cls / np.linalg.norm(cls, axis=1, keepdims=True)
    cfg = CopartConfig()
    stride = fitting_stride(cfg.stride or bb.patch_size, bb.patch_size, bb.image_size)
    flipped = [np.ascontiguousarray(im[:, ::-1]) for im in ims]
    fmasks = [np.ascontiguousarray(m[:, ::-1]) for m in masks]
    out: dict[str, np.ndarray] = {"cls": 1.0 - cls @ cls.T}
    dense = [object_features(x, bb, mk, cfg.layer, cfg.facet, stride, True, cfg.crop_margin, saliency=False)
             for x, mk in ((ims, masks), (flipped, fmasks))]  # fmt: skip
    F = [d.features / np.linalg.norm(d.features, axis=-1, keepdims=True).clip(1e-8) for d in dense]
    M = [cell_masks(d) for d in dense]
    for key, b in (("grid", 0), ("grid_flipped", 1)):
        out[key] = np.array([[grid_distance(F[0][i], M[0][i], F[b][j], M[b][j]) for j in range(n)] for i in range(n)])
    S = [square_silhouette(m) for m in masks]
    out["silhouette"] = np.array(
        [[1 - (S[i] & S[j]).sum() / max((S[i] | S[j]).sum(), 1) for j in range(n)] for i in range(n)]
    )
    return out


def cluster_row(scene: Any, inst: Any, bb: Any) -> dict[str, Any]:
    recs = scene.images_of(inst.id)
    ims = [read_image(scene.path(r.file))[0] for r in recs]
    masks = [read_mask(scene.path(r.mask)) for r in recs]
    Rs = [scene.camera(r).R for r in recs]
    n = len(recs)
    true = square(pair_angles(Rs), n)
    mirror = np.array([[np.degrees(np.arccos(np.clip((np.trace(MIRROR @ Rs[j] @ MIRROR @ Rs[i].T) - 1) / 2, -1, 1)))
                        for j in range(n)] for i in range(n)])  # fmt: skip
    off = ~np.eye(n, dtype=bool)
    rng = np.random.default_rng(inst.id)
    row: dict[str, Any] = {
        "views": n,
        "true_nearest_deg": round(float(np.median(np.where(off, true, np.inf).min(1))), 1),
        "random_view_deg": round(float(np.median([true[i, rng.choice(np.flatnonzero(off[i]))] for i in range(n)])), 1),
    }
    for key, D in distances(ims, masks, bb).items():
        ref = mirror if key == "grid_flipped" else true
        mask = off if key != "grid_flipped" else np.ones_like(off)
        nearest = np.where(mask, D, np.inf).argmin(1)
        row[key] = {"spearman": round(float(spearmanr(D[mask], ref[mask]).statistic), 3),
                    "nearest_deg": round(float(np.median(ref[np.arange(n), nearest])), 1)}  # fmt: skip
    return row


KEYS = ("cls", "grid", "grid_flipped", "silhouette")


def _median(xs: list[float], digits: int = 1) -> float:
    return round(float(np.median(xs)), digits)


def main() -> None:
    t0 = time.time()
    settings = get_settings()
    bb = resolve_backbone(settings.backbone, None, settings.weights_dir, "cpu", strict=True).backbone
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in SIZES:
            for seed in SEEDS:
                scene = ladder_world(Path(tmp) / f"w{seed}-{size}", seed, size)
                for inst in scene.truth.instances:
                    row = {"world": seed, "size": size, "instance": inst.id, "family": inst.family,
                           **cluster_row(scene, inst, bb)}  # fmt: skip
                    rows.append(row)
                    print(row, flush=True)
    summary: dict[str, Any] = {}
    for size in SIZES:
        rs = [r for r in rows if r["size"] == size]
        summary[f"{size} px: true nearest view, median (deg)"] = _median([r["true_nearest_deg"] for r in rs])
        summary[f"{size} px: a random view, median (deg)"] = _median([r["random_view_deg"] for r in rs])
        for k in KEYS:
            summary[f"{size} px, {k}: Spearman with the angle, median"] = _median([r[k]["spearman"] for r in rs], 3)
            summary[f"{size} px, {k}: nearest view by it, median (deg)"] = _median([r[k]["nearest_deg"] for r in rs])
    res = {"machine": machine_info(), "backbone": bb.name, "seconds": round(time.time() - t0), "summary": summary,
           "rows": rows}  # fmt: skip
    md = ["| figure | value |", "| --- | --- |", *[f"| {k} | {v} |" for k, v in summary.items()], "",
          "| world | px | cluster | true nearest / random view (deg) | "
          + " | ".join(f"{k}: Spearman, nearest (deg)" for k in KEYS) + " |",
          "| --- | --- | --- | --- |" + " --- |" * len(KEYS)]  # fmt: skip
    for r in rows:
        cells = [f"{r[k]['spearman']}, {r[k]['nearest_deg']}" for k in KEYS]
        md.append(f"| {r['world']} | {r['size']} | {r['instance']} {r['family']} | {r['true_nearest_deg']} / "
                  f"{r['random_view_deg']} | " + " | ".join(cells) + " |")  # fmt: skip
    title = "What the backbone's features know of the views' arrangement (issue 16)"
    write_profile("view-features", res, title, f"method in its docstring; worlds {SEEDS}, {SIZES} px, {bb.name}", md)
    print(json.dumps(summary, indent=1))


if __name__ == "__main__":
    main()
