"""How rigid are co-part keypoint tracks on real photographs? (issue 15 (c), a diagnosis, not a suite)

On the middlebury-dino set (24 views over a hemisphere), the DINOv2-initialised backbone's co-part
keypoints are triangulated from the TRUE cameras and their reprojection residuals summarised
(:func:`miner_core.bench.real.track_residuals`: a rigid 3D point gives about a pixel). Variants: the
feature layer, the keypoint of a part in an image (bounding-box centre as the paper's code, centroid of
its cells, centroid of its largest connected piece) and the number of parts. Writes
``benchmarks/profiles/copart-tracks.md``. Run: ``.venv/bin/python benchmarks/profiles/copart_tracks.py``.
"""

from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy import ndimage

from miner_core.bench.common import machine_info
from miner_core.bench.real import dino_set, load_cameras, track_residuals
from miner_core.features.backbones import resolve_backbone
from miner_core.features.copart import CopartConfig, copart_segments, fitting_stride
from miner_core.features.grid import cell_centres
from miner_core.features.preprocess import box_to_original, crop_box, object_box, to_tensor
from miner_core.io.images import read_mask, read_rgb
from miner_core.settings import Settings

torch.set_num_threads(2)
d = dino_set()
stems, cams = load_cameras(d / "cameras.json", d / "images")
imgs = [read_rgb(next((d / "images").glob(s + ".*"))) for s in stems]
masks = [read_mask(d / "masks" / f"{s}.png") for s in stems]
bb = resolve_backbone("dinov2_vits14_focus", None, Settings().weights_dir, "cpu", strict=True).backbone
cfg0 = CopartConfig()
size, patch = bb.image_size, bb.patch_size
stride = fitting_stride(cfg0.stride or patch, patch, size)
boxes = [object_box(m, cfg0.crop_margin) for m in masks]
prepared = [crop_box(img, bx, size) for img, bx in zip(imgs, boxes, strict=True)]
pmasks = [crop_box(m, bx, size, nearest=True) for m, bx in zip(masks, boxes, strict=True)]


def features(layer: int) -> tuple[np.ndarray, np.ndarray]:
    feats, sals = [], []
    for b in range(0, len(prepared), 8):
        x = to_tensor(prepared[b : b + 8], pmasks[b : b + 8])
        with torch.inference_mode():
            feats.append(bb.dense_features(x, layer=layer, facet="key", stride=stride).float().numpy())
            sals.append(bb.cls_saliency(x, stride=stride).float().numpy())
    return np.concatenate(feats), np.concatenate(sals)


def keypoints(seg: np.ndarray, kept: np.ndarray, rule: str) -> np.ndarray:
    """(F, P, 2) keypoints in each photo's pixels by ``rule`` (bbox | centroid | largest), NaN = missing."""
    pts = np.full((seg.shape[0], len(kept), 2), np.nan)
    for i in range(seg.shape[0]):
        for p, k in enumerate(kept):
            m = seg[i] == k
            if rule == "largest" and m.any():
                lab, n = ndimage.label(m)
                m = lab == 1 + int(np.argmax(ndimage.sum(m, lab, range(1, n + 1))))
            rr, cc = np.nonzero(m)
            if len(rr) < cfg0.min_cells:
                continue
            box_centre = ((rr.min() + rr.max()) / 2, (cc.min() + cc.max()) / 2)
            r, c = box_centre if rule == "bbox" else (rr.mean(), cc.mean())
            pts[i, p] = box_to_original(np.array([[cell_centres(c, patch, stride), cell_centres(r, patch, stride)]]),
                                        boxes[i], size)[0]  # fmt: skip
    return pts


VARIANTS = [
    (-1, "bbox", {}),
    (-1, "centroid", {}),
    (-1, "largest", {}),
    (9, "bbox", {}),
    (9, "largest", {}),
    (-1, "bbox", {"n_segments": 12, "n_keep": 12}),
    (-1, "largest", {"n_segments": 16, "n_keep": 16}),
]
cache = {layer: features(layer) for layer in {v[0] for v in VARIANTS}}
m = machine_info()
lines = ["# Co-part keypoint tracks on middlebury-dino under the true cameras", "",
         f"{m['cpu']} ({m['cpus']} CPUs), torch {m['torch']}; backbone {bb.name}; `{Path(__file__).name}`", "",
         "| layer | keypoint | parts (K, kept) | tracks | median of the tracks' median residual (px) "
         "| per track (px) |",
         "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
for layer, rule, over in VARIANTS:
    res = copart_segments(*cache[layer], patch, stride, replace(cfg0, **over))
    rows = track_residuals(keypoints(res.segments, res.kept, rule), cams)
    med = [r["median_px"] for r in rows]
    lines.append(f"| {layer} | {rule} | {res.n_segments}, {len(res.kept)} | {len(rows)} | "
                 f"{np.median(med):.1f} | {', '.join(f'{x:.0f}' for x in med)} |")  # fmt: skip
    print(lines[-1], flush=True)
(Path(__file__).parent / "copart-tracks.md").write_text("\n".join(lines) + "\n")
