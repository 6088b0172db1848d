"""The acceptance rule of a mined shape: the reprojection loss, the mirror symmetry, then the views' agreement,
each reason named."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from miner_core.io.meshes import save_mesh
from miner_core.pipeline.mining import camera_sources, held_asymmetry, rejection_reason, shape_record
from miner_core.pipeline.run_names import run_dir
from miner_core.recon.report import ClusterReport, ClusterScore, ImageScore, InitReport, LeftOut, Timings


def test_a_shape_within_both_limits_is_accepted() -> None:
    assert rejection_reason(0.05, 0.2, accept_max_loss=0.0677, accept_max_disagreeing=0.3) is None
    assert rejection_reason(0.0677, 0.3, accept_max_loss=0.0677, accept_max_disagreeing=0.3) is None  # inclusive


def test_a_loose_loss_is_named_first() -> None:
    reason = rejection_reason(0.08, 0.9, accept_max_loss=0.0677, accept_max_disagreeing=0.3)
    assert reason == "reprojection loss 0.08 above 0.0677"


def test_views_that_disagree_reject_a_shape_of_low_loss() -> None:
    reason = rejection_reason(0.01, 0.5, accept_max_loss=0.0677, accept_max_disagreeing=0.3)
    assert reason == "50% of its views disagree with the hull of the others (at most 30%)"


@pytest.mark.parametrize("disagreeing", [None, 1.0])
def test_no_measure_or_the_check_off_accepts_on_the_loss_alone(disagreeing: float | None) -> None:
    assert rejection_reason(0.01, disagreeing, accept_max_loss=0.0677, accept_max_disagreeing=1.0) is None


def test_a_lopsided_shape_of_low_loss_is_rejected_with_its_asymmetry() -> None:
    kw = {"accept_max_loss": 0.0677, "accept_max_disagreeing": 0.3, "accept_max_asymmetry": 0.018}
    assert rejection_reason(0.01, 0.0, mirror_asymmetry=0.018, **kw) is None  # inclusive
    reason = rejection_reason(0.01, 0.9, mirror_asymmetry=0.0312, **kw)  # named before the agreement
    assert reason == (
        "not mirror-symmetric: asymmetry 0.0312 about its best mirror plane (at most 0.018; wrong cameras carve "
        "lopsided shapes)"
    )
    assert rejection_reason(0.08, 0.0, mirror_asymmetry=0.5, **kw) == "reprojection loss 0.08 above 0.0677"
    assert rejection_reason(0.01, 0.0, mirror_asymmetry=None, **kw) is None  # not measured: not a reason


@pytest.mark.parametrize(("source", "accepted"), [("copart", False), ("points", True), ("cameras", True)])
def test_only_co_part_cameras_are_held_to_the_symmetry_check(tmp_path: Path, source: str, accepted: bool) -> None:
    """Point tracks and given cameras come from the object's own points: their shapes keep the figure but
    are not rejected for it (a real object is only nearly symmetric)."""
    mesh = trimesh.creation.box(extents=(1.0, 0.5, 0.3))
    save_mesh(mesh, tmp_path / "mesh.ply")
    cam = {"file": "a", "R": np.eye(3).tolist(), "t": [0.0, 0.0, 3.0], "K": np.eye(3).tolist()}
    (tmp_path / "cameras.json").write_text(json.dumps({"images": [cam]}))
    rec = shape_record(tmp_path, _report(source), {"a": "0" * 64}, accept_max_loss=0.0677, accept_max_asymmetry=0.02)
    assert rec.accepted is accepted and rec.mirror_asymmetry == 0.03
    assert (rec.rejected_reason or "").startswith("not mirror-symmetric") is not accepted
    assert held_asymmetry(0.03, source) == (None if accepted else 0.03)


def test_the_images_the_reconstruction_left_out_go_to_the_catalogue_with_why(tmp_path: Path) -> None:
    """The report's ``init.left_out`` (by file stem) becomes the shape row's ``left_out`` (by sha256)."""
    save_mesh(trimesh.creation.box(extents=(1.0, 0.5, 0.3)), tmp_path / "mesh.ply")
    cam = {"file": "a", "R": np.eye(3).tolist(), "t": [0.0, 0.0, 3.0], "K": np.eye(3).tolist()}
    (tmp_path / "cameras.json").write_text(json.dumps({"images": [cam]}))
    report = _report("points")
    report.init.left_out = [LeftOut(file="b", reason="sees 3 reconstructed point tracks (need 16)")]
    rec = shape_record(tmp_path, report, {"a": "0" * 64, "b": "1" * 64}, accept_max_loss=0.0677)
    assert rec.left_out == {"1" * 64: "sees 3 reconstructed point tracks (need 16)"}
    assert [p.image_sha256 for p in rec.poses] == ["0" * 64]


def test_the_camera_source_of_each_reconstructed_cluster_is_read_from_its_report(tmp_path: Path) -> None:
    """The benches learn which shapes the check holds from the run's reports; a cluster that failed (no
    report) has no entry."""
    base = run_dir(tmp_path, "r") / "clusters"
    for cid, source in ((0, "copart"), (2, "points"), (11, "cameras")):
        (base / f"{cid:03d}" / "out").mkdir(parents=True)
        (base / f"{cid:03d}" / "out" / "report.json").write_text(json.dumps(_report(source).to_json()))
    (base / "001" / "images").mkdir(parents=True)  # not reconstructed
    assert camera_sources(tmp_path, "r") == {0: "copart", 2: "points", 11: "cameras"}


def _report(source: str) -> ClusterReport:
    """A one-image report of asymmetry 0.03 whose cameras came from ``source``."""
    return ClusterReport(
        images=[ImageScore(file="a", reprojection_loss=0.01, one_minus_iou=0.1)],
        cluster=ClusterScore(
            reprojection_loss=0.01, one_minus_iou=0.1, mesh_level=0.5, faces=12, mirror_asymmetry=0.03
        ),
        init=InitReport(source=source),
        timings_s=Timings(init=0.0, optimise=0.0, mesh_and_score=0.0),
        working_size=(64, 64),
        image_size=(64, 64),
        device="cpu",
        settings={"backend": "grid"},
    )
