"""Point tracks on real photographs (middlebury-dino, calibrated): rigid under the true cameras, and the
incremental structure from motion that registers them recovers the true rotations; the chaining rule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from miner_core.bench.real import dino_set, load_cameras, track_residuals
from miner_core.errors import InputError
from miner_core.features.point_tracks import chain_tracks, point_tracks
from miner_core.geometry.incremental import incremental_factorization
from miner_core.io.images import read_mask, read_rgb
from miner_core.metrics.cameras import rotation_errors


@pytest.fixture(scope="module")
def dino() -> tuple[list[np.ndarray], list[np.ndarray], list]:  # type: ignore[type-arg]
    d = dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    return ([read_rgb(d / "images" / f"{s}.png") for s in stems], [read_mask(d / "masks" / f"{s}.png") for s in stems],
            cams)  # fmt: skip


@pytest.fixture(scope="module")
def dino_tracks(dino):  # type: ignore[no-untyped-def]
    return point_tracks(*dino[:2])


def test_dino_tracks_are_rigid_and_register_the_true_cameras(dino, dino_tracks) -> None:  # type: ignore[no-untyped-def]
    _, _, cams = dino
    tr = dino_tracks
    assert tr.points.shape[:2][0] == 24 and tr.points.shape[1] > 200
    med = np.median([r["median_px"] for r in track_residuals(tr.points, cams)])
    assert med < 1.0  # measured 0.64 px; co-part keypoints: 46.5, dense DINOv2 matches: 7-14
    inc = incremental_factorization(tr.points)
    assert len(inc.views) >= 10  # measured 11 of 24
    err = rotation_errors(inc.factorization.rotations(), np.stack([cams[f].R for f in inc.views]))
    assert err.median_deg < 3.0 and err.errors_deg.max() < 10.0  # measured 1.8 and 7.7 deg


def test_large_photos_give_the_tracks_of_small_ones(dino, dino_tracks) -> None:  # type: ignore[no-untyped-def]
    """The dino's photos scaled 8 x (2560 x 1920) are detected at the same 640 px: about as many tracks,
    registered as well, in the large photos' pixels."""
    import cv2

    imgs, masks, cams = dino
    big = [cv2.resize(im, None, fx=8, fy=8, interpolation=cv2.INTER_CUBIC) for im in imgs]
    big_masks = [cv2.resize(m.astype(np.uint8), None, fx=8, fy=8, interpolation=cv2.INTER_NEAREST) > 0 for m in masks]
    small, large = dino_tracks, point_tracks(big, big_masks)
    assert abs(large.points.shape[1] - small.points.shape[1]) <= 0.1 * small.points.shape[1]
    inc = incremental_factorization(large.points)
    assert len(inc.views) >= 10
    err = rotation_errors(inc.factorization.rotations(), np.stack([cams[f].R for f in inc.views]))
    assert err.median_deg < 3.0
    both = np.isfinite(large.points).all(2)
    assert np.nanmax(large.points[both]) > 8 * 200  # in the large photos' pixels


def test_mismatched_masks_are_named(dino) -> None:  # type: ignore[no-untyped-def]
    imgs, masks, _ = dino
    with pytest.raises(InputError, match="2 masks for 3 images"):
        point_tracks(imgs[:3], masks[:2])


def test_chain_tracks_joins_pairs_and_drops_conflicts() -> None:
    a = np.array
    links = [(0, 1, a([0, 1]), a([5, 6])), (1, 2, a([5, 6]), a([7, 8])), (0, 2, a([1]), a([9]))]
    tracks = chain_tracks(10, 3, links, min_views=3)
    # 0:0 - 1:5 - 2:7 is a track; 0:1 - 1:6 - 2:8 and 0:1 - 2:9 put two keypoints of image 2 together
    assert [t.tolist() for t in tracks] == [[[0, 0], [1, 5], [2, 7]]]
    assert chain_tracks(10, 3, [], 3) == []


def test_reconstruct_cli_rejects_an_unknown_track_source(tmp_path: Path) -> None:
    from miner_core.recon.cluster_reconstruction import read_cluster

    with pytest.raises(InputError, match="--tracks: unknown 'sift'; valid: auto, copart, points"):
        read_cluster(tmp_path, tmp_path, keypoint_source="sift")


def test_reconstruct_from_point_tracks_on_the_dino(tmp_path: Path) -> None:
    """The whole path without cameras, as ``SHAPEMINER_TRACKS=auto`` (the default) takes it: point tracks
    place enough of the photos, so their cameras are kept (no upright prior, no pose search, no camera
    steps, whatever the configuration asked); against the true cameras and the visual hull from all 24.
    Measured: 11 views, 1.3 deg, F1 0.970, the focal 4 x the image size (``benchmarks/real.md``, 800 steps;
    the true focal is 5.2 x)."""
    import json

    from miner_core.bench.real import reference_hull
    from miner_core.io.meshes import load_mesh
    from miner_core.metrics.shape import evaluate_shape
    from miner_core.recon.cluster_reconstruction import reconstruct_cluster
    from miner_core.recon.optimize import ReconConfig

    d = dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    truth = dict(zip(stems, cams, strict=True))
    out = reconstruct_cluster(d / "images", tmp_path / "p", ReconConfig(iters=400), masks_dir=d / "masks",
                              keypoint_source="auto")  # fmt: skip
    rep = out.report
    assert rep.init.source == "points" and rep.init.tracks and rep.init.tracks > 200
    assert rep.init.tracks_choice == {"requested": "auto", "used": "points"}
    assert rep.init.camera_prior == "none" and rep.init.pose_search is None
    assert not any(rep.settings[k] for k in ("optimize_rotation", "optimize_translation", "optimize_focal"))
    used = [e.file for e in rep.images]
    assert len(used) >= 10 and len(used) + len(rep.init.left_out) == 24
    assert all("reconstructed point tracks (need 16)" in lo.reason for lo in rep.init.left_out)
    est = {e["file"]: np.asarray(e["R"]) for e in json.loads(out.cameras_json.read_text())["images"]}
    err = rotation_errors(np.stack([est[s] for s in used]), np.stack([truth[s].R for s in used]),
                          allow_reflection=False)  # fmt: skip
    assert err.median_deg < 3.0
    # the focal the tracks fit best, near the true one (about 1650 px at 320 px), written in the image frame
    assert rep.init.focal is not None and 2.0 <= rep.init.focal["factor"] <= 8.0
    written = {c["K"][0][0] for c in json.loads(out.cameras_json.read_text())["images"]}
    assert written == {rep.init.focal["factor"] * 320}
    hull = reference_hull([read_mask(d / "masks" / f"{s}.png") for s in stems], cams)
    f1 = evaluate_shape(load_mesh(out.mesh_ply), hull, align=True).f1
    assert f1 > 0.93  # 0.973 at these 400 steps; 0.840 at the paper's focal, before choose_focal


def test_auto_needs_six_and_a_third_of_the_images() -> None:
    from miner_core.recon.cluster_reconstruction import ClusterInputs, points_suffice

    def placed(n: int) -> ClusterInputs:
        return ClusterInputs("points", Path("f"), [f"i{k}" for k in range(n)], [], 8, 8)

    assert points_suffice(placed(11), 24) is None  # the dino: 11 of 24
    assert points_suffice(placed(8), 24) is None
    assert points_suffice(placed(7), 24) == "point tracks placed 7 of 24 images (need 8)"
    assert points_suffice(placed(5), 12) == "point tracks placed 5 of 12 images (need 6)"


def test_an_unknown_tracks_setting_names_the_valid_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    from miner_core.settings import Settings

    monkeypatch.setenv("SHAPEMINER_TRACKS", "sift")
    with pytest.raises(ValueError, match="unknown 'sift'; valid: auto, copart, points"):
        Settings()
