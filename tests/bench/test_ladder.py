"""miner_core.bench.ladder: a rung's score and picture against the truth (closed forms), the summary against
hand-computed means and ratios, and the first two rungs of a small world against its ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from miner_core.bench import ladder
from miner_core.evaluation.oracle import visual_hull
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import evaluate_shape


def test_a_moved_copy_of_the_truth_scores_one_and_its_picture_lands_on_the_truth() -> None:
    # an L of two boxes: no symmetry, so the alignment is unique
    a, b = trimesh.creation.box(extents=(1.0, 0.4, 0.6)), trimesh.creation.box(extents=(0.2, 0.8, 0.2))
    b.apply_translation((0.4, 0.6, 0.2))
    gt = trimesh.util.concatenate([a, b])
    moved = gt.copy()
    M = np.eye(4)
    M[:3, :3] = 1.7 * Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    M[:3, 3] = (0.3, -2.0, 1.1)
    moved.apply_transform(M)
    r = ladder._scored(moved, gt, loss=0.25)
    assert r["f1"] == pytest.approx(1.0, abs=1e-3)
    # the CD of two independent surface samples of the truth itself is the floor; CPD between two samples
    # leaves about 1 % of the size (measured: CD 0.0083 against the floor 0.0073, vertices 0.015 of 1.2)
    floor = evaluate_shape(gt, gt, align=False).cd
    assert floor <= r["cd"] < 1.25 * floor and r["loss"] == 0.25
    # the picture's mesh is the truth again, vertex for vertex (the copy keeps the vertex order), where a
    # wrong frame would be off by the 2-unit translation or the 1.7 scale
    np.testing.assert_allclose(r["mesh"].vertices, gt.vertices, atol=0.03)


def test_no_mesh_scores_none_and_keeps_the_reason() -> None:
    r = ladder._scored(None, trimesh.creation.box(), error="no cluster")
    assert r == {"f1": None, "cd": None, "error": "no cluster"}


def _rung(f1: float | None, **extra: Any) -> dict[str, Any]:
    return {"f1": f1, "cd": None if f1 is None else 1.0 - f1, **extra}


def test_the_summary_gives_the_mean_spread_ratio_and_medians_of_each_rung() -> None:
    rows = []
    for oracle, mined, rot, loss in ((0.8, 0.4, 10.0, 0.1), (0.5, None, None, None), (1.0, 0.9, 30.0, 0.3)):
        row: dict[str, Any] = {k: _rung(0.6) for k in ladder.RUNGS}
        row["oracle"] = _rung(oracle)
        row["mined:silhouette"] = _rung(mined, rotation_error_deg=rot, loss=loss)
        rows.append(row)
    clusters = [{"backbone": "silhouette", "instances_shown": n} for n in (1, 2, 4)]
    clusters.append({"backbone": "dinov2_vits14_focus", "instances_shown": 1})
    s = ladder._summary(rows, clusters)
    assert s["shapes"] == 3
    assert s["oracle"]["f1_mean"] == pytest.approx((0.8 + 0.5 + 1.0) / 3)
    assert s["oracle"]["f1_std"] == pytest.approx(np.std([0.8, 0.5, 1.0]))
    assert s["oracle"]["ratio_to_oracle_mean"] == pytest.approx(1.0)
    assert s["oracle"]["cd_mean"] == pytest.approx(1.0 - (0.8 + 0.5 + 1.0) / 3)
    m = s["mined:silhouette"]
    assert m["scored"] == 2 and m["f1_mean"] == pytest.approx(0.65)
    assert m["ratio_to_oracle_mean"] == pytest.approx((0.4 / 0.8 + 0.9 / 1.0) / 2)
    assert m["rotation_error_median_deg"] == pytest.approx(20.0) and m["loss_median"] == pytest.approx(0.2)
    assert m["clusters"] == 3 and m["instances_shown_per_cluster_mean"] == pytest.approx(7 / 3)
    assert s["mined:dinov2_vits14_focus"]["clusters"] == 1
    assert s["true_cameras"]["ratio_to_oracle_mean"] == pytest.approx(np.mean([0.6 / 0.8, 0.6 / 0.5, 0.6 / 1.0]))
    assert s["true_cameras"]["rotation_error_median_deg"] is None


def test_the_hull_and_the_field_from_the_true_cameras_recover_a_chair(tmp_path: Path) -> None:
    scene = ladder.ladder_world(tmp_path / "w", seed=9, size=64, shapes=1, views=6)
    inst = scene.truth.instances[0]
    ims = scene.images_of(inst.id)
    gt = load_mesh(scene.path(inst.mesh))
    masks, cams = [read_mask(scene.path(i.mask)) for i in ims], [scene.camera(i) for i in ims]
    rungs = ladder._field_rungs(masks, cams, gt, unoccluded=[True] * 5 + [False])
    assert rungs["oracle"]["views"] == 5 and rungs["oracle"]["f1_all_views"] == pytest.approx(
        ladder._scored(visual_hull(masks, cams).to_mesh(), gt)["f1"]
    )
    # measured on this world (seed 9, a chair, no occluder): hull 0.88 from 5 views, 0.91 from 6, field 0.93, its
    # bounding box 0.49
    box = ladder._scored(trimesh.creation.box(extents=gt.extents), gt)["f1"]
    assert box < 0.6
    assert inst.family == "chair"
    assert rungs["oracle"]["f1"] > 0.8 and rungs["true_cameras"]["f1"] > 0.8
    assert rungs["true_cameras"]["loss"] > 0 and "loss" not in rungs["oracle"]


def test_the_filter_figures_count_the_accepted_shapes_by_hand() -> None:
    """Defaults: loss <= 0.0677, the agreement check off, asymmetry <= the settings' default."""
    from miner_core.settings import Settings

    lim = float(Settings.model_fields["accept_max_asymmetry"].default)
    clusters = [
        {"seed": 1, "instance": 0, "f1": 0.8, "loss": 0.03, "mirror_asymmetry": lim / 2},  # accepted, good
        {"seed": 1, "instance": 1, "f1": 0.3, "loss": 0.03, "mirror_asymmetry": lim * 2},  # lopsided: rejected, bad
        {"seed": 1, "instance": 1, "f1": 0.6, "loss": 0.03, "mirror_asymmetry": lim * 3},  # lopsided: a good one lost
        {"seed": 2, "instance": 0, "f1": 0.4, "loss": 0.03, "mirror_asymmetry": None},  # not measured: accepted, bad
        {"seed": 2, "instance": 1, "f1": 0.9, "loss": 0.5, "mirror_asymmetry": 0.0},  # loss: rejected, good
        {"seed": 2, "instance": None, "f1": None, "loss": 0.01},  # junk only: not scored
    ]
    oracle = {(1, 0): 0.9, (1, 1): 0.8, (2, 0): 0.7, (2, 1): 1.0}
    on = ladder.filter_figures(clusters, oracle, None)
    assert (on["shapes"], on["accepted"], on["max_asymmetry"]) == (5, 2, lim)
    assert on["precision"] == pytest.approx(0.5) and on["recall"] == pytest.approx(1 / 3)
    assert on["mean_f1_accepted"] == pytest.approx(0.6)
    assert on["accepted_ratio_to_oracle"] == pytest.approx(0.6 / 0.8)  # accepted: (1, 0) and (2, 0)
    off = ladder.filter_figures(clusters, oracle, float("inf"))
    assert off["accepted"] == 4 and off["precision"] == pytest.approx(0.5) and off["recall"] == pytest.approx(2 / 3)
    ratio = np.mean([0.8, 0.3, 0.6, 0.4]) / np.mean([0.9, 0.8, 0.8, 0.7])
    assert off["accepted_ratio_to_oracle"] == pytest.approx(ratio)
    # the good lopsided shape, its cameras from point tracks: not held to the check (rows without a source are
    # taken as co-part, as the benches assumed before it was recorded)
    clusters[2]["camera_source"], clusters[1]["camera_source"] = "points", "copart"
    tracks = ladder.filter_figures(clusters, oracle, None)
    assert tracks["accepted"] == 3 and tracks["precision"] == pytest.approx(2 / 3)
    assert tracks["recall"] == pytest.approx(2 / 3)
    assert tracks["f05"] == pytest.approx(1.25 * (2 / 3) * (2 / 3) / (0.25 * (2 / 3) + 2 / 3))
    # a loss limit above 0.5 lets the good high-loss shape in; one below 0.03 rejects everything
    loose = ladder.filter_figures(clusters, oracle, None, max_loss=0.6)
    assert (loose["accepted"], loose["max_loss"]) == (4, 0.6) and loose["recall"] == pytest.approx(1.0)
    tight = ladder.filter_figures(clusters, oracle, float("inf"), max_loss=0.02)
    assert tight["accepted"] == 0 and tight["precision"] == 1.0 and tight["recall"] == 0.0
    assert tight["f05"] == 0.0 and tight["accepted_ratio_to_oracle"] is None
    # an accepted shape whose instance has no oracle hull: no ratio, the other figures as before
    partial = ladder.filter_figures(clusters, {k: v for k, v in oracle.items() if k != (1, 0)}, None)
    assert partial["accepted_ratio_to_oracle"] is None and partial["precision"] == tracks["precision"]


def test_the_suite_summarises_each_image_size_apart(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The suite's bookkeeping with the rungs replaced by known rows: one summary per size, one table row per
    shape, the plot written."""

    class World:
        def __init__(self, size: int) -> None:
            self.size = size

    def rows_of(scene: World, seed: int, resolved: Any, tmp: Path) -> tuple[list[Any], list[Any]]:
        f1 = scene.size / 200  # 0.48 at 96 px, 0.64 at 128 px
        rows = [{"seed": seed, "px": scene.size, "instance": i, "family": "chair",
                 **{k: _rung(f1 / (1 + i)) for k in ladder.RUNGS}} for i in range(2)]  # fmt: skip
        clusters = [{"seed": seed, "px": scene.size, "backbone": "silhouette", "images": 9, "instances_shown": 3}]
        return rows, clusters

    monkeypatch.chdir(tmp_path)
    (tmp_path / "benchmarks").mkdir()
    monkeypatch.setattr(ladder, "ladder_world", lambda root, seed, size: World(size))
    monkeypatch.setattr(ladder, "_world_rows", rows_of)
    monkeypatch.setattr(ladder, "_turntables", lambda scene, rows, meshes, path: path)
    out = ladder.bench_ladder(seeds=(3,), sizes=(96, 128))
    s = out["summary"]
    assert s["shapes @96px"] == 2 and s["shapes @128px"] == 2 and s["sizes"] == [96, 128]
    assert s["copart:silhouette @96px"]["f1_mean"] == pytest.approx((0.48 + 0.24) / 2)
    assert s["mined:dinov2_vits14_focus @128px"]["f1_mean"] == pytest.approx((0.64 + 0.32) / 2)
    assert s["oracle_keypoints @128px"]["ratio_to_oracle_mean"] == pytest.approx(1.0)
    assert s["mined:silhouette @96px"]["instances_shown_per_cluster_mean"] == 3.0
    assert s["mined:dinov2_vits14_focus @96px"]["clusters"] == 0
    assert [(r["px"], r["instance"]) for r in out["instances"]] == [(96, 0), (96, 1), (128, 0), (128, 1)]
    assert (tmp_path / "benchmarks" / "ladder.png").stat().st_size > 10_000
