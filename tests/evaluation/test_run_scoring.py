"""Scoring a run against the truth, and the acceptance threshold chosen on it (closed forms)."""

from __future__ import annotations

import numpy as np
import pytest

from miner_core.evaluation.run_scoring import accept_scores, choose_accept_threshold


def test_accept_scores_closed_form() -> None:
    losses = np.array([0.1, 0.2, 0.3, 0.5, 0.6])
    good = np.array([True, True, False, True, False])
    p, r, f = accept_scores(losses, good, 0.25, beta=1.0)
    assert (p, r) == (1.0, 2 / 3) and f == pytest.approx(0.8)
    p, r, f = accept_scores(losses, good, 0.55, beta=0.5)
    assert (p, r) == (0.75, 1.0) and f == pytest.approx(1.25 * 0.75 / (0.25 * 0.75 + 1.0))


def test_choose_threshold_maximises_f_beta_between_samples() -> None:
    losses = [0.1, 0.2, 0.3, 0.5, 0.6]
    f1s = [0.9, 0.8, 0.3, 0.7, 0.1]
    ch = choose_accept_threshold(losses, f1s, good_f1=0.5, beta=0.5)
    # cuts 0.15, 0.25, 0.4, 0.55, 0.66: F0.5 = .714, .909, .667, .789, .652 -> 0.25 (midway 0.2 | 0.3)
    assert ch.threshold == pytest.approx(0.25) and ch.precision == 1.0 and ch.recall == pytest.approx(2 / 3)
    assert ch.f_beta == pytest.approx(1.25 * (2 / 3) / (0.25 + 2 / 3)) and (ch.n, ch.n_good) == (5, 3)
    # every shape good: accept all, the cut 10 % above the largest loss
    assert choose_accept_threshold([0.3, 0.1], [0.9, 0.6]).threshold == pytest.approx(0.33)
    # no good shape: the smallest cut
    assert choose_accept_threshold([0.3, 0.1, 0.2], [0.1, 0.2, 0.3]).threshold == pytest.approx(0.15)
    with pytest.raises(ValueError, match="one F1 per loss"):
        choose_accept_threshold([0.1], [])
