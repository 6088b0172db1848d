"""miner_core.bench.real's helpers: the real set's loading, the reference hull, track rigidity (closed forms)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from miner_core.bench.real import dino_set, load_cameras, reference_hull, track_residuals
from miner_core.errors import InputError
from miner_core.io.images import read_mask


def test_rigid_tracks_leave_no_residual_and_moving_ones_do() -> None:
    d = dino_set()
    _, cams = load_cameras(d / "cameras.json", d / "images")
    X = np.array([[0.0, 0.04, 0.0], [0.02, 0.06, -0.01], [-0.02, 0.03, 0.02]])
    pts = np.stack([c.project(X).uv for c in cams[:8]])  # (8, 3, 2) exact projections
    pts[0, 2] = np.nan  # unseen in one view
    rows = track_residuals(pts, cams[:8])
    assert [r["views"] for r in rows] == [8, 8, 7]
    assert max(r["max_px"] for r in rows) < 1e-3
    pts[::2, 1] += 30.0  # a "keypoint" that slides by 30 px in every other view is no rigid point
    assert track_residuals(pts, cams[:8])[1]["median_px"] > 5


def test_reference_hull_lies_in_the_box_the_set_states() -> None:
    d = dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    hull = reference_hull([read_mask(d / "masks" / f"{s}.png") for s in stems], cams, resolution=64)
    lo, hi = hull.bounds
    # README of the set: about (-0.042, 0.002, -0.038) to (0.031, 0.089, 0.036); conservative masks dilate it
    np.testing.assert_allclose(lo, [-0.042, 0.002, -0.038], atol=0.012)
    np.testing.assert_allclose(hi, [0.031, 0.089, 0.036], atol=0.012)


def test_missing_set_is_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHAPEMINER_REAL_DATA", str(tmp_path))
    with pytest.raises(InputError, match="real-photo set not found"):
        dino_set()


def test_mined_picture_draws_the_placed_photos_with_the_hull_under_their_true_cameras(tmp_path: Path) -> None:
    """A run of one cluster of 3 photos (2 placed under their true cameras, the hull as its mesh) and one photo
    in no cluster: 2 rows; the placed tiles carry the silhouette's tint, the others are the photos as they are."""
    import json

    from miner_core.bench.real import mined_picture
    from miner_core.io.images import read_rgb

    d = dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    hull = reference_hull([read_mask(d / "masks" / f"{s}.png") for s in stems], cams, resolution=48)
    c = tmp_path / "run" / "clusters" / "000"
    (c / "images").mkdir(parents=True)
    (c / "out").mkdir()
    for s in stems[:3]:
        (c / "images" / f"{s}.png").symlink_to(d / "images" / f"{s}.png")
    hull.export(c / "out" / "mesh.ply")
    placed = [{"file": f"{s}.png", "R": cams[k].R.tolist(), "t": cams[k].t.tolist(), "K": cams[k].K.tolist()}
              for k, s in enumerate(stems[:2])]  # fmt: skip
    (c / "out" / "cameras.json").write_text(json.dumps({"images": placed}))
    img = read_rgb(mined_picture(tmp_path / "run", d / "images", stems[:4], tmp_path / "p.png", height=60))
    w = round(cams[0].width * 60 / cams[0].height)
    assert img.shape[0] == 2 * (60 + 4)  # two rows of 60 px tiles, 2 px padding above and below each
    tiles = [img[2:62, 2 + k * (w + 4) : 2 + k * (w + 4) + w].astype(float) for k in range(3)]
    raw = [read_rgb(d / "images" / f"{s}.png") for s in stems[:3]]
    plain = [cv2.resize(r, (w, 60), interpolation=cv2.INTER_AREA).astype(float) for r in raw]
    below_label = slice(12, 60)  # the label's dark band covers the top rows of every tile
    diffs = [np.abs(t[below_label] - p[below_label]).mean() for t, p in zip(tiles, plain, strict=True)]
    assert diffs[0] > 5 and diffs[1] > 5 and diffs[2] < 1  # tinted where placed; the left-out photo as it is
