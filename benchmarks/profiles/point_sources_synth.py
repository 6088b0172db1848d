"""Do the synthetic worlds hold points of the object that a matcher finds? (issue 16: "a source of many
correspondences", the next step named at stop 36)

On two fresh ladder-kind worlds (seeds 901 and 902, which nothing else uses; 96 and 128 px;
:func:`miner_core.bench.ladder.ladder_world`), for each instance's true cluster with the world's masks, two
point sources that the co-part keypoints could be replaced by:

* **SIFT point tracks** (:func:`miner_core.features.point_tracks.point_tracks`, the pipeline's own first try,
  defaults; and with ``max_upscale=6``, detection on the crop scaled up to the 640 px the defaults were chosen
  at), which can only work where the instance keeps one texture over its views (``per-instance``; the
  ``per-image`` instances draw a new texture for each view);
* **dense DINOv2 patch matches** (mutual nearest neighbours, affine epipolar RANSAC, chained:
  ``dense_matches.py`` beside this file, its defaults and layer 9), which match by meaning and so could work
  on either texture mode.

Each track seen in 3 or more views is triangulated from the TRUE cameras and reprojected
(:func:`miner_core.bench.real.track_residuals`): a point of the object leaves about a pixel. Reported per
cluster: tracks, views per track, the median of the tracks' median residuals, the share of tracks within
3 px, and the views that see at least 16 tracks (the pipeline's ``POINT_TRACK_MIN_SUPPORT`` to place a view).
For scale: the co-part keypoints leave 4-11 px on worlds 501 and 502 (``keypoint-consistency.md``), the
corrupted oracle keypoints of rung 3 2.3-2.5 px. Nothing is chosen here.
Writes ``benchmarks/profiles/point-sources-synth.md`` (its findings, :data:`FINDINGS`, were written after the run)
and ``.json``; ``--summary-only`` rewrites the Markdown from the committed JSON.
Run from the repository root: ``PYTHONPATH=. .venv/bin/python benchmarks/profiles/point_sources_synth.py`` (12 minutes
on 2 cores beside the ladder).
"""

import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from dense_matches import MatchConfig, dense_tracks

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import ladder_world
from miner_core.bench.real import track_residuals
from miner_core.features.backbones import resolve_backbone
from miner_core.features.point_tracks import PointTrackConfig, point_tracks
from miner_core.io.images import read_mask, read_rgb
from miner_core.recon.cluster_reconstruction import POINT_TRACK_MIN_SUPPORT
from miner_core.settings import get_settings

torch.set_num_threads(2)
SEEDS, SIZES = (901, 902), (96, 128)
OUT = Path(__file__).parent


def track_figures(pts: np.ndarray, cams: list[Any]) -> dict[str, Any]:
    """Tracks (F, P, 2) against the true cameras."""
    vis = np.isfinite(pts[..., 0])
    med = np.array([r["median_px"] for r in track_residuals(pts, cams)]) if pts.shape[1] else np.zeros(0)
    return {"tracks": int(pts.shape[1]), "views_per_track": float(vis.sum(0).mean()) if pts.shape[1] else 0.0,
            "residual_px": float(np.median(med)) if len(med) else None,
            "within_3px": float(np.mean(med < 3)) if len(med) else None,
            "views_placeable": int((vis.sum(1) >= POINT_TRACK_MIN_SUPPORT).sum()), "views": len(cams)}  # fmt: skip


SOURCES = ("sift", "sift x6", "dinov2 dense", "dinov2 dense, layer 9")


def tracks_of(source: str, imgs: list[Any], masks: list[Any], backbone: Any) -> np.ndarray:
    """(F, P, 2) tracks of one of :data:`SOURCES`."""
    if source.startswith("sift"):
        cfg = PointTrackConfig(max_upscale=6.0) if source == "sift x6" else PointTrackConfig()
        return point_tracks(imgs, masks, cfg=cfg).points
    return dense_tracks(imgs, backbone, masks, MatchConfig(layer=9) if source.endswith("9") else MatchConfig())


def world_rows(seed: int, size: int, backbone: Any) -> list[dict[str, Any]]:
    """One row per instance of world ``seed`` at ``size`` px and per source of :data:`SOURCES`."""
    scene = ladder_world(Path(tempfile.mkdtemp()) / "w", seed, size)
    rows = []
    for inst in scene.truth.instances:
        ims = scene.images_of(inst.id)
        imgs, masks = [read_rgb(scene.path(i.file)) for i in ims], [read_mask(scene.path(i.mask)) for i in ims]
        cams = [scene.camera(i) for i in ims]
        for name in SOURCES:
            pts = tracks_of(name, imgs, masks, backbone)
            row = {"seed": seed, "px": size, "instance": inst.id, "family": inst.family,
                   "texture": inst.texture_mode, "source": name, **track_figures(pts, cams)}  # fmt: skip
            print(row, flush=True)
            rows.append(row)
    return rows


def _med(xs: list[Any]) -> str:
    xs = [x for x in xs if x is not None]
    return f"{np.median(xs):.2f}" if xs else "-"


def summary(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| source | texture | px | clusters | tracks (median) | views per track | residual under the true cameras "
             "(median px) | tracks within 3 px | views placeable (of 10) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for src in dict.fromkeys(r["source"] for r in rows):
        for tex in ("per-instance", "per-image"):
            for px in SIZES:
                g = [r for r in rows if r["source"] == src and r["texture"] == tex and r["px"] == px]
                if g:
                    cols = ("tracks", "views_per_track", "residual_px", "within_3px", "views_placeable")
                    meds = " | ".join(_med([r[c] for r in g]) for c in cols)
                    lines.append(f"| {src} | {tex} | {px} | {len(g)} | {meds} |")
    return lines


FINDINGS = [
    "What the run of 2026-12-22 showed (written after it):",
    "",
    "- **Neither source gives points of the object.** Under the true cameras SIFT's tracks miss by 7-23 px (median",
    "  per group; an object spans a median 68 px at 96 px and 91 px at 128), the dense DINOv2 matches by 4.6-9.0 px,",
    "  no closer than the co-part keypoints they would replace (4.2-11.4 px on worlds 501 and 502,",
    "  `keypoint-consistency.md`). Only 0-26 % of the tracks are within 3 px.",
    "- **SIFT does not find the textures' points even where the texture is one over the views** (`per-instance`):",
    "  the procedural patterns (stripes, checks, waves over the object's coordinates) repeat, the light moves with",
    "  the camera, and 96-128 px renders give 3-22 tracks per cluster. No view sees the 16 tracks the pipeline needs",
    "  to place it, so `keypoint_source=auto` falls back to the co-part keypoints on every cluster, as the demo's",
    "  reports say. Scaling the crops up 6x for detection gives more tracks, not better ones.",
    "- **The tracks are short**: 3.1-3.7 views of 10 for every source, the visibility pattern with which even exact",
    "  tracks factorized 55-62 degrees off on the middlebury dino (`dense-matches.md`).",
    '- So "a source of many correspondences" (stop 36\'s next step) is not in these renders for the matchers here; a',
    "  camera source for them would have to be learned or come from a cue other than matching.",
]


def main() -> None:
    if "--summary-only" in sys.argv:  # the tables again from the committed JSON
        res = json.loads((OUT / "point-sources-synth.json").read_text())
    else:
        t0 = time.time()
        rb = resolve_backbone("dinov2_vits14_focus", None, get_settings().weights_dir, "cpu", strict=True)
        rows = [r for s in SEEDS for px in SIZES for r in world_rows(s, px, rb.backbone)]
        res = {"machine": machine_info(), "seconds": round(time.time() - t0), "rows": rows}
    title = f"Point sources on the synthetic worlds (issue 16), seeds {SEEDS}, the true clusters"
    write_profile("point-sources-synth", res, title, "method in its docstring; medians over clusters",
                  [*summary(res["rows"]), "", *FINDINGS])  # fmt: skip


if __name__ == "__main__":
    main()
