"""The ``perturbed`` suite: bundle adjustment from perturbed true cameras on a held-out world, against the
visual hull from the true cameras."""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import evaluate_shape

if TYPE_CHECKING:
    pass

from miner_core.bench.common import geometry_world

HELD_OUT_SEED = 307  # no test, demo or bench tunes on this world


def bench_perturbed(n_instances: int = 6, rotation_deg: float = 15.0, focal: float = 0.25) -> dict[str, Any]:
    """Bundle adjustment from the true cameras perturbed by ``rotation_deg`` (R' = dR R) and focal lengths
    scaled within +-``focal``, on a held-out world made like the geometry world (seed ``HELD_OUT_SEED``,
    12 views, 128 px): F1 after CPD against the visual hull from the true cameras."""
    from miner_core.evaluation.oracle import visual_hull
    from miner_core.io.images import read_mask
    from miner_core.pipeline.demo import perturb_cameras
    from miner_core.recon.mesh import extract_mesh
    from miner_core.recon.optimize import ReconConfig, reconstruct

    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory() as tmp:
        scene = geometry_world(Path(tmp), seed=HELD_OUT_SEED)
        for inst in scene.truth.instances[:n_instances]:
            ims = scene.images_of(inst.id)
            gt = load_mesh(scene.path(inst.mesh))
            masks = [read_mask(scene.path(i.mask)) for i in ims]
            cams = [scene.camera(i) for i in ims]
            oracle = float(evaluate_shape(visual_hull(masks, cams).to_mesh(), gt, align=False).f1)
            off = perturb_cameras(cams, np.random.default_rng(inst.id), rotation_deg=rotation_deg, focal=focal)
            t0 = time.perf_counter()
            res = reconstruct(masks, off, ReconConfig())
            seconds = time.perf_counter() - t0
            f1 = float(evaluate_shape(extract_mesh(res.field, masks, res.cameras).mesh, gt, align=True).f1)
            rows.append(
                {
                    "instance": inst.id,
                    "family": inst.family,
                    "oracle_f1": oracle,
                    "f1_ba": f1,
                    "ratio": f1 / oracle if oracle else None,
                    "seconds": round(seconds, 1),
                }
            )
    ratios = [r["ratio"] for r in rows if r["ratio"] is not None]
    return {
        "summary": {
            "oracle_f1": float(np.mean([r["oracle_f1"] for r in rows])),
            "f1_ba": float(np.mean([r["f1_ba"] for r in rows])),
            "ratio_of_means": float(np.mean([r["f1_ba"] for r in rows]) / np.mean([r["oracle_f1"] for r in rows])),
            "ratio_mean": float(np.mean(ratios)),
            "ratio_min": float(np.min(ratios)),
            "seconds_per_cluster": float(np.mean([r["seconds"] for r in rows])),
            "rotation_deg": rotation_deg,
            "focal": focal,
        },
        "targets": {"ratio_of_means": ">= 0.85"},
        "instances": rows,
    }
