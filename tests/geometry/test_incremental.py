"""Incremental scaled-orthographic structure from motion: exact recovery on sparse tracks where the global
alternation fails, weakly supported views left out, outliers rejected, the gauge, degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from miner_core.errors import InputError
from miner_core.geometry.factorization import measurement_matrix, rigid_factorization
from miner_core.geometry.frame import pixel_scale_matrix
from miner_core.geometry.incremental import incremental_factorization, resect_scaled_orthographic
from miner_core.metrics.cameras import rotation_errors


def ring_tracks(F: int = 16, P: int = 400, seed: int = 0, noise: float = 0.0):  # type: ignore[no-untyped-def]
    """Cameras on a ring (azimuth 360/F apart, elevation 20-40 deg) seeing points on a unit sphere; a point
    is tracked in the views whose azimuth lies within 40 deg of its own (3-5 views: sparse, as real point
    tracks are). Returns tracks (F, P, 2) with NaN, rotations (F, 3, 3)."""
    rng = np.random.default_rng(seed)
    az = np.arange(F) * 2 * np.pi / F
    el = np.radians(rng.uniform(20, 40, F))
    R = np.stack(
        [
            Rotation.from_euler("xz", [-(np.pi / 2 + e), -(a + np.pi / 2)]).as_matrix()
            for a, e in zip(az, el, strict=True)
        ]
    )
    X = rng.normal(size=(P, 3))
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    paz = np.arctan2(X[:, 1], X[:, 0])
    s = rng.uniform(50, 70, F)
    t = rng.uniform(100, 140, (F, 2))
    pts = np.einsum("f,fij,pj->fpi", s, R[:, :2], X) + t[:, None]
    near = np.abs(np.angle(np.exp(1j * (paz[None] - az[:, None])))) < np.radians(40)
    pts[~near] = np.nan
    return pts + rng.normal(0, noise, pts.shape), R


class TestRecovery:
    def test_exact_sparse_tracks_are_recovered(self) -> None:
        pts, R = ring_tracks()
        views_per_track = np.isfinite(pts).all(2).sum(0)
        assert 2 <= np.median(views_per_track) <= 5  # the sparse pattern of real point tracks
        inc = incremental_factorization(pts)
        assert inc.views.tolist() == list(range(16))
        err = rotation_errors(inc.factorization.rotations(), R)
        assert err.errors_deg.max() < 0.1
        assert inc.factorization.residuals.max() < 1e-3
        # the result reproduces every observation it kept
        obs = pts[np.ix_(inc.views, inc.points)]
        seen = np.isfinite(obs).all(2)
        np.testing.assert_allclose(inc.factorization.project()[seen], obs[seen], atol=1e-3)

    def test_where_the_global_alternation_stops_short(self) -> None:
        pts, R = ring_tracks(noise=0.5, seed=1)
        W, v = measurement_matrix(pts)
        glob = rotation_errors(rigid_factorization(W, v, seed=0).rotations(), R).median_deg
        inc = rotation_errors(incremental_factorization(pts).factorization.rotations(), R).median_deg
        assert inc < 1.0 and inc < glob

    def test_gauge_is_the_factorizations(self) -> None:
        pts, _ = ring_tracks(seed=2)
        S = incremental_factorization(pts).factorization.points
        np.testing.assert_allclose(S.mean(0), 0.0, atol=1e-9)
        assert np.sqrt((S**2).sum(1).mean()) == pytest.approx(1.0, abs=1e-9)

    def test_mapped_follows_a_resize(self) -> None:
        pts, _ = ring_tracks(seed=3)
        fact = incremental_factorization(pts).factorization
        A = pixel_scale_matrix(0.5, 0.5)
        m = fact.mapped(A)
        proj = fact.project()
        np.testing.assert_allclose(m.project(), proj @ A[:2, :2].T + A[:2, 2], atol=1e-9)
        np.testing.assert_allclose(m.residuals, fact.residuals * 0.5)


class TestRobustness:
    def test_weakly_supported_view_is_left_out_with_its_support(self) -> None:
        pts, R = ring_tracks(seed=4)
        seen = np.nonzero(np.isfinite(pts[5]).all(1))[0]
        pts[5, seen[6:]] = np.nan  # view 5 keeps 6 tracks
        inc = incremental_factorization(pts, min_support=16)
        assert 5 not in inc.views and len(inc.views) == 15
        assert inc.support[5] <= 6
        err = rotation_errors(inc.factorization.rotations(), R[inc.views])
        assert err.errors_deg.max() < 0.1

    def test_wrong_matches_are_rejected(self) -> None:
        """2 % of the observations moved by 20-40 px: the final adjustment rejects them. The cameras then
        sit 4.4 deg off (median), not 0.1: the wrong matches that the seed's trimmed fit keeps bend its
        three-view structure (3.3 deg after the first adjustment), and the growth does not undo it; at 5 %
        the seed is 7.7 deg off. A limit of the method, stated in the module docstring. Measured: 75 % of the
        moved observations rejected, 2.2 % of the others."""
        pts, R = ring_tracks(seed=5, noise=0.3)
        rng = np.random.default_rng(0)
        vis = np.argwhere(np.isfinite(pts).all(2))
        bad = vis[rng.choice(len(vis), len(vis) // 50, replace=False)]
        pts[bad[:, 0], bad[:, 1]] += rng.uniform(20, 40, (len(bad), 2)) * rng.choice([-1, 1], (len(bad), 2))
        inc = incremental_factorization(pts)
        assert len(inc.views) == 16
        assert rotation_errors(inc.factorization.rotations(), R[inc.views]).median_deg < 6.0
        rej = inc.factorization.rejected
        is_bad = np.zeros(pts.shape[:2], bool)
        is_bad[bad[:, 0], bad[:, 1]] = True
        bad_kept = is_bad[np.ix_(inc.views, inc.points)]
        assert rej[bad_kept].mean() > 0.6 and rej[~bad_kept].mean() < 0.05

    def test_no_seed_names_the_tracks(self) -> None:
        pts, _ = ring_tracks(P=30)
        with pytest.raises(InputError, match="no three views share 16 tracks"):
            incremental_factorization(pts)


def test_resection_is_exact_on_noise_free_points() -> None:
    rng = np.random.default_rng(0)
    X = rng.normal(size=(10, 3))
    R = Rotation.random(random_state=1).as_matrix()
    uv = 42.0 * X @ R[:2].T + [10.0, -5.0]
    rv, ls, t = resect_scaled_orthographic(X, uv)
    np.testing.assert_allclose(Rotation.from_rotvec(rv).as_matrix(), R, atol=1e-9)
    assert np.exp(ls) == pytest.approx(42.0)
    np.testing.assert_allclose(t, [10.0, -5.0], atol=1e-9)
