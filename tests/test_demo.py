"""The demo end to end on a small world, as `make demo` runs it."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from miner_core.demo import run_demo
from miner_core.mesh_io import load_mesh
from miner_core.metrics.clustering import clustering_scores
from miner_core.metrics.shape import evaluate_shape
from miner_core.scene import load_scene


def test_demo_small(tmp_path: Path) -> None:
    res = run_demo(tmp_path, shapes=2, views=6, size=64, seed=1)
    assert len(res.rows) == 2
    scene = load_scene(res.world_dir)
    for r in res.rows:
        hull = load_mesh(r["mesh"])
        gt = load_mesh(scene.path(scene.truth.instances[r["instance"]].mesh))
        # the hull from true silhouettes contains the object (up to the voxel size)
        assert hull.volume >= 0.95 * gt.volume
        # the reported score is the score of the mesh written to disk
        assert evaluate_shape(hull, gt, align=False).f1 == r["f1"]
        assert Path(r["ba_mesh"]).is_file()
    # bundle adjustment recovers from the perturbed cameras (the supplementary's ablation)
    assert np.mean([r["f1_perturbed_ba"] for r in res.rows]) > np.mean([r["f1_perturbed_no_ba"] for r in res.rows])
    img = Image.open(res.picture)
    assert img.format == "PNG" and img.height >= 2 * 64
    summary = json.loads(res.summary_json.read_text())
    assert len(summary["instances"]) == 2
    c = summary["clustering"]
    assert c == res.clustering and c["backbone"] == "silhouette" and c["images"] == 12
    # the reported scores are those of the reported labels
    truth = {Path(im.file).name: im.instance for im in scene.truth.images}
    files = sorted(c["cluster_of"])
    again = clustering_scores([truth[f] for f in files], [c["cluster_of"][f] for f in files])
    assert again.nmi == pytest.approx(c["nmi"], rel=1e-12) and c["clustered"] == sum(
        v is not None for v in c["cluster_of"].values()
    )
    assert Image.open(res.clusters_picture).format == "PNG"
