"""The threshold suite's agreement figures against hand-counted detections."""

from __future__ import annotations

import pytest

from miner_core.bench.threshold import _with_agreement, _with_symmetry


def _row(loss: float, disagreeing: float | None, f1: float) -> dict[str, float | None]:
    return {"reprojection_loss": loss, "views_disagreeing": disagreeing, "f1": f1}


def test_the_agreement_check_joins_the_loss_threshold() -> None:
    rows = [
        _row(0.01, 0.0, 0.8),  # accepted, good
        _row(0.02, 0.9, 0.2),  # low loss, views disagree: rejected by the check (a bad shape)
        _row(0.03, None, 0.3),  # not measured: accepted on its loss (bad)
        _row(0.04, 0.6, 0.7),  # rejected by the check (a good shape lost)
        _row(0.20, 0.0, 0.9),  # rejected by the loss (good)
    ]
    out = _with_agreement(rows, threshold=0.1, good_f1=0.5, beta=0.5, limit=0.5)
    assert out["accept_max_disagreeing"] == 0.5
    # accepted: rows 0 and 2; good: rows 0, 3, 4
    assert out["precision_with_agreement"] == pytest.approx(0.5)
    assert out["recall_with_agreement"] == pytest.approx(1 / 3)
    assert out["f05_with_agreement"] == pytest.approx(1.25 * 0.5 / 3 / (0.25 * 0.5 + 1 / 3))
    assert out["mean_f1_accepted_with_agreement"] == pytest.approx(0.55)
    off = _with_agreement(rows, threshold=0.1, good_f1=0.5, beta=0.5, limit=1.0)
    assert off["precision_with_agreement"] == pytest.approx(0.5)
    assert off["recall_with_agreement"] == pytest.approx(2 / 3)


def test_the_symmetry_check_joins_the_loss_threshold() -> None:
    rows = [
        {**_row(0.01, 0.0, 0.8), "mirror_asymmetry": 0.01},  # accepted, good
        {**_row(0.02, 0.0, 0.2), "mirror_asymmetry": 0.05},  # lopsided: rejected (a bad shape)
        {**_row(0.03, 0.0, 0.6), "mirror_asymmetry": None},  # not measured: accepted on its loss (good)
        {**_row(0.20, 0.0, 0.9), "mirror_asymmetry": 0.0},  # rejected by the loss (good)
    ]
    out = _with_symmetry(rows, threshold=0.1, good_f1=0.5, beta=0.5, limit=0.02)
    assert out["accept_max_asymmetry"] == 0.02
    assert out["precision_with_symmetry"] == pytest.approx(1.0)
    assert out["recall_with_symmetry"] == pytest.approx(2 / 3)
    assert out["mean_f1_accepted_with_symmetry"] == pytest.approx(0.7)
    # the lopsided shape's cameras from point tracks: not held to the check (rows without a source: co-part)
    rows[1]["camera_source"] = "points"
    tracks = _with_symmetry(rows, threshold=0.1, good_f1=0.5, beta=0.5, limit=0.02)
    assert tracks["precision_with_symmetry"] == pytest.approx(2 / 3)
    assert tracks["mean_f1_accepted_with_symmetry"] == pytest.approx((0.8 + 0.2 + 0.6) / 3)
