"""The ``synth`` suite: the synthetic world's speed and camera consistency."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

from miner_core.bench.common import peak_rss_mib
from miner_core.synthetic.checks import reprojection_check
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world


def bench_synth() -> dict[str, Any]:
    """Speed of the synthetic world (300 images at 128 px, target <= 60 s) and camera consistency of the
    acceptance world (6 shapes x 5 views, seed 3), checked by ray casting."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s = generate_world(SynthConfig(shapes=30, views=10, size=128, seed=0), Path(tmp) / "big")
        seconds = time.perf_counter() - t0
        generate_world(SynthConfig(shapes=6, views=5, size=128, seed=3), Path(tmp) / "acc")
        check = reprojection_check(load_scene(Path(tmp) / "acc"))
    return {
        "summary": {
            "images": s.n_images,
            "seconds_300_images_128px": round(seconds, 2),
            "images_per_second": round(s.n_images / seconds, 1),
            "reprojection_iou_median": check.median,
            "reprojection_iou_min": check.minimum,
            "peak_rss_mib": round(peak_rss_mib(), 1),
        },
        "targets": {
            "seconds_300_images_128px": "<= 60",
            "reprojection_iou_median": ">= 0.95",
            "reprojection_iou_min": ">= 0.8",
        },
    }
