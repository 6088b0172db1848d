"""``shapeminer demo`` end to end on a small world: through the mining flow, scored against the truth; the
reported figures are recomputed here from the manifest and the meshes on disk."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from miner_core.io.meshes import load_mesh
from miner_core.metrics.clustering import clustering_scores
from miner_core.metrics.shape import evaluate_shape
from miner_core.pipeline.mining import rejection_reason
from miner_core.synthetic.scene import load_scene
from tests.cli.runner import run


@pytest.mark.slow
def test_demo_small(tmp_path: Path, prefect_env: Callable[[Path], dict[str, str]]) -> None:
    env = {**prefect_env(tmp_path / "prefect"), "SHAPEMINER_DATA_DIR": str(tmp_path / "data"),
           "SHAPEMINER_BACKBONE": "dino_vits8", "SHAPEMINER_WEIGHTS_DIR": str(tmp_path / "no-weights"),
           "SHAPEMINER_DATABASE_URL": f"sqlite:///{tmp_path}/catalogue.db",
           "SHAPEMINER_STORE_URL": f"file://{tmp_path}/store"}  # fmt: skip
    out = tmp_path / "demo"
    r = run("demo", "--out", str(out), "--shapes", "2", "--views", "6", "--size", "64", "--iters", "100", env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    out_text = " ".join(r.stdout.split())
    assert "stand-in `silhouette` is in use" in out_text and "shapeminer models fetch" in out_text
    assert "masks: the world's true silhouettes (provided)" in out_text
    summary = json.loads((out / "summary.json").read_text())
    manifest = json.loads((out / "manifest.json").read_text())
    scene = load_scene(out / "world")
    assert len(scene.truth.images) == 13  # 2 x 6 and one junk image

    # NMI over the object images, an unclustered image in one shared noise label
    truth = {Path(im.file).name: im.instance for im in scene.truth.images}
    label = {im["file"]: im["cluster"] for im in manifest["images"]}
    objects = sorted(f for f, i in truth.items() if i is not None)
    again = clustering_scores([truth[f] for f in objects], [-1 if label[f] is None else label[f] for f in objects])
    assert summary["nmi"] == pytest.approx(again.nmi, abs=1e-12) and summary["nmi"] >= 0.6
    assert summary["object_images"] == 12 and summary["instances"] == 2

    by_id = {i.id: i for i in scene.truth.instances}
    shapes = [c for c in summary["clusters"] if c["shape_id"] is not None]
    assert len(shapes) == summary["shapes"] >= 1
    for c in shapes:  # each reported F1 is the F1 of the mesh on disk against its majority instance
        m = evaluate_shape(load_mesh(c["mesh_path"]), load_mesh(scene.path(by_id[c["instance"]].mesh)))
        assert c["f1"] == pytest.approx(m.f1, abs=1e-9)
        # the filter's rule with the run's limits (the agreement check off by default)
        rule = rejection_reason(c["reprojection_error"], c["views_disagreeing"], summary["accept_max_loss"], 1.0,
                                c["mirror_asymmetry"], summary["accept_max_asymmetry"])  # fmt: skip
        assert c["mirror_asymmetry"] is not None and c["accepted"] == (rule is None)
    # the printed line: the accepted shapes' mean F1 (or none) and every scored shape's
    acc = [c["f1"] for c in shapes if c["accepted"]]
    assert summary["mean_f1_all"] == pytest.approx(np.mean([c["f1"] for c in shapes]), abs=1e-12)
    line = f"Accepted shapes: {len(acc)}, mean F1@0.05 {np.mean(acc):.3f}" if acc else "Accepted shapes: none"
    assert f"{line}; all {len(shapes)} shapes: mean F1@0.05 {summary['mean_f1_all']:.3f}." in out_text
    for name, rows in (("clusters.png", len(manifest["clusters"])), ("turntables.png", len(shapes))):
        img = Image.open(out / name)
        assert img.format == "PNG" and img.height >= rows * 64, name
    assert Image.open(out / "error_vs_f1.png").format == "PNG"

    r = run("demo", "--out", str(out), "--shapes", "2", "--views", "6", "--size", "64", "--iters", "100", env=env)
    assert r.returncode == 0, r.stderr[-3000:]  # a rerun resumes from the cache and reports the same
    keys = ("cluster", "size", "instance", "shape_id", "reprojection_error", "accepted")
    rerun = json.loads((out / "summary.json").read_text())["clusters"]
    assert [[c[k] for k in keys] for c in rerun] == [[c[k] for k in keys] for c in summary["clusters"]]
    # F1 and CD again from the same meshes (CPD's float sums may differ in the last bits between processes)
    assert [c["f1"] for c in rerun] == pytest.approx([c["f1"] for c in summary["clusters"]], abs=1e-9)
    assert "Cached" in r.stdout + r.stderr
