"""The ``metrics`` suite: the shape metrics' speed and the visual-hull oracle per family."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from miner_core.bench.common import peak_rss_mib
from miner_core.evaluation.oracle import oracle_scene
from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import evaluate_shape
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world


def bench_metrics() -> dict[str, Any]:
    """Shape metrics: time per evaluation with and without CPD alignment, F1 after undoing a random
    similarity, and the visual-hull oracle per family (8 views, 128 px)."""
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        generate_world(SynthConfig(shapes=7, views=8, size=128, seed=11), Path(tmp) / "w")
        scene = load_scene(Path(tmp) / "w")
        t0 = time.perf_counter()
        oracle = oracle_scene(scene)
        oracle_seconds = (time.perf_counter() - t0) / len(oracle)
        for o in oracle:
            gt = load_mesh(scene.path(scene.truth.instances[o.instance].mesh))
            moved: trimesh.Trimesh = gt.copy()
            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=o.instance).as_matrix() * (0.6 + 0.2 * o.instance)
            T[:3, 3] = [0.5, -1.0, 2.0]
            moved.apply_transform(T)
            t1 = time.perf_counter()
            al = evaluate_shape(moved, gt, align=True)
            t_align = time.perf_counter() - t1
            t1 = time.perf_counter()
            evaluate_shape(gt, gt, align=False)
            t_plain = time.perf_counter() - t1
            rows.append(
                {
                    "instance": o.instance,
                    "family": o.family,
                    "oracle_f1": o.metrics.f1,
                    "oracle_cd": o.metrics.cd,
                    "copy_f1_after_alignment": al.f1,
                    "copy_cd_after_alignment": al.cd,
                    "seconds_align": round(t_align, 2),
                    "seconds_no_align": round(t_plain, 3),
                }
            )
    return {
        "summary": {
            "oracle_f1_mean": float(np.mean([r["oracle_f1"] for r in rows])),
            "copy_f1_after_alignment_min": float(np.min([r["copy_f1_after_alignment"] for r in rows])),
            "seconds_align_mean": float(np.mean([r["seconds_align"] for r in rows])),
            "seconds_no_align_mean": float(np.mean([r["seconds_no_align"] for r in rows])),
            "oracle_seconds_per_instance": round(oracle_seconds, 2),
            "peak_rss_mib": round(peak_rss_mib(), 1),
        },
        "instances": rows,
    }
