"""Rigid groups and the cluster merges they imply: exact tracks of two rigid objects with false matches
between them (the groups are the objects, the merges follow the rule), the merge rule on its own, retrieval
pairs against a brute-force reference, and the middlebury-dino split by viewpoint into two clusters, which
its point tracks join again with their true cameras."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from miner_core.bench.real import dino_set, load_cameras
from miner_core.errors import InputError
from miner_core.features.rigid_groups import (
    RigidGroupConfig,
    candidate_pairs,
    merge_by_groups,
    register_clusters,
    rigid_groups,
)
from miner_core.io.images import read_mask, read_rgb
from miner_core.metrics.cameras import rotation_errors


def _two_objects(false_tracks: int, seed: int = 0) -> np.ndarray:
    """(16, P, 2) tracks: views 0-7 see object A's 60 points, views 8-15 object B's 60 (scaled orthographic
    cameras, 0.3 px noise), plus ``false_tracks`` tracks of random pixels in views 0, 1, 8 and 9 (matches a
    verification let through between the objects)."""
    rng = np.random.default_rng(seed)
    blocks = []
    for obj in range(2):
        X = rng.normal(size=(60, 3))
        R = Rotation.random(8, random_state=seed + obj).as_matrix()
        uv = 40.0 * np.einsum("fij,pj->fpi", R[:, :2], X) + 160.0 + rng.normal(0, 0.3, size=(8, 60, 2))
        full = np.full((16, 60, 2), np.nan)
        full[8 * obj : 8 * obj + 8] = uv
        blocks.append(full)
    junk = np.full((16, false_tracks, 2), np.nan)
    junk[[0, 1, 8, 9]] = rng.uniform(0, 320, size=(4, false_tracks, 2))
    return np.concatenate([*blocks, junk], axis=1)


@pytest.fixture(scope="module")
def two_groups() -> list[list[int]]:
    return rigid_groups(_two_objects(false_tracks=20), min_support=16)


class TestRigidGroups:
    def test_two_objects_are_two_groups_despite_false_matches(self, two_groups: list[list[int]]) -> None:
        assert sorted(map(sorted, two_groups)) == [list(range(8)), list(range(8, 16))]

    def test_no_shared_tracks_no_group(self) -> None:
        pts = _two_objects(0)
        pts[:, :, :] = np.nan
        assert rigid_groups(pts, 16) == []

    def test_merges_follow_the_groups(self, two_groups: list[list[int]]) -> None:
        # object A split by viewpoint into clusters 0 and 1; object B in cluster 2 and unclustered; one view of
        # B mis-clustered into cluster 0
        labels = np.array([0, 0, 0, 1, 1, 1, -1, 0, 2, 2, 2, 2, 2, -1, -1, 0])
        out = merge_by_groups(labels, two_groups, RigidGroupConfig())
        assert out.merges == [[0, 1]]
        a, b = out.labels[0], out.labels[8]
        assert a != b and (out.labels[:8] == a).all()
        assert (out.labels[8:15] == b).all() and out.labels[15] == a  # the mis-clustered view moves nothing
        assert sorted(i for i, _ in out.attached) == [6, 13, 14]
        assert a == 0 and b == 1  # ids by decreasing size: 9 images, then 7


class TestMergeRule:
    def test_a_lone_view_does_not_merge(self) -> None:
        out = merge_by_groups(np.array([0, 0, 0, 1, 1, 1]), [[0, 1, 2, 3]], RigidGroupConfig(min_views=2))
        assert out.merges == [] and out.labels.tolist() == [0, 0, 0, 1, 1, 1]

    def test_groups_chain_through_earlier_merges(self) -> None:
        # group 1 joins clusters 0 and 1; group 2 holds one image of each, two of the merged cluster
        labels = np.array([0, 0, 1, 1, 0, 1, -1, -1, 2, 2, 2, 2, 2])
        out = merge_by_groups(labels, [[0, 1, 2, 3], [4, 5, 6, 7]], RigidGroupConfig(min_views=2))
        assert out.merges == [[0, 1]]
        assert out.labels[:8].tolist() == [0] * 8 and out.labels[8:].tolist() == [1] * 5

    def test_a_group_of_unclustered_images_becomes_a_cluster(self) -> None:
        labels = np.array([0, 0, 0, 0, 0, -1, -1, -1, -1, -1, -1])
        out = merge_by_groups(labels, [[5, 6, 7, 8, 9]], RigidGroupConfig(min_size=5))
        assert out.labels.tolist() == [0] * 5 + [1] * 5 + [-1] and out.created == [1]
        small = merge_by_groups(labels, [[5, 6, 7]], RigidGroupConfig(min_size=5))
        assert small.labels.tolist() == labels.tolist() and small.created == []

    def test_a_created_cluster_can_be_merged_later(self) -> None:
        labels = np.array([0, 0, 0, -1, -1, -1, -1, -1])
        out = merge_by_groups(labels, [[3, 4, 5, 6, 7], [0, 1, 3, 4]], RigidGroupConfig(min_size=5))
        # group 1 makes images 3-7 a cluster; group 2 holds two of it and two of cluster 0, and joins them
        assert out.labels.tolist() == [0] * 8 and out.created == [0]
        assert out.merges == []  # merges name clusters from before the groups: only cluster 0 was one

    def test_bad_config_is_named(self) -> None:
        with pytest.raises(InputError, match="rigid groups"):
            RigidGroupConfig(min_views=0)


def test_candidate_pairs() -> None:
    cfg = RigidGroupConfig(all_pairs_max=5, neighbours=3)
    assert candidate_pairs(None, 5, cfg) == [(i, j) for i in range(5) for j in range(i + 1, 5)]
    rng = np.random.default_rng(1)
    E = rng.normal(size=(40, 8)).astype(np.float32)
    E /= np.linalg.norm(E, axis=1, keepdims=True)
    sim = E @ E.T
    np.fill_diagonal(sim, -np.inf)
    ref = {(min(i, int(j)), max(i, int(j))) for i in range(40) for j in np.argsort(-sim[i])[:3]}
    assert candidate_pairs(E, 40, cfg) == sorted(ref)
    with pytest.raises(InputError, match="embeddings"):
        candidate_pairs(None, 40, cfg)


def test_dino_split_by_viewpoint_is_joined_with_its_true_cameras() -> None:
    """The dino's ring cut into two clusters by azimuth (12 views each), every fourth view unclustered: its
    point tracks register views of both into one group, which merges them, with the true rotations."""
    d = dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    imgs = [read_rgb(d / "images" / f"{s}.png") for s in stems]
    masks = [read_mask(d / "masks" / f"{s}.png") for s in stems]
    centres = np.stack([-c.R.T @ c.t for c in cams])
    centres -= centres.mean(0)
    axes = np.linalg.svd(centres, full_matrices=False)[2][:2]  # the plane of the ring
    u, v = (centres @ axes.T).T
    labels = (np.arctan2(v, u) > np.median(np.arctan2(v, u))).astype(np.int64)
    labels[::4] = -1
    calls: list[tuple[str, int, int]] = []
    out = register_clusters(imgs, masks, labels, progress=lambda *a: calls.append(a))
    assert out.pairs == 276 and out.merges == [[0, 1]]  # 24 images: every pair
    assert calls[0] == ("register", 64, 276) and calls[-1] == ("register", 276, 276)
    first = out.groups[0]
    assert len(first) >= 10  # measured 11
    assert len({int(labels[i]) for i in first} - {-1}) == 2
    assert all(out.labels[i] == out.labels[first[0]] for i in first)
    from miner_core.features.point_tracks import point_tracks
    from miner_core.geometry.incremental import incremental_factorization

    sub = [imgs[i] for i in first], [masks[i] for i in first]
    inc = incremental_factorization(point_tracks(*sub).points)
    err = rotation_errors(inc.factorization.rotations(), np.stack([cams[first[v]].R for v in inc.views]))
    assert err.median_deg < 3.0
