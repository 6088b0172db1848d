"""Co-part keypoints: closed-form bounding-box centres, saliency voting, the part-mask oracle ablation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from miner_core.errors import InputError
from miner_core.features.copart import CopartConfig, copart_segments, keypoints_from_backbone
from miner_core.features.standin import SilhouetteBackbone
from miner_core.io.images import read_mask, read_rgb
from miner_core.synthetic.oracle_features import keypoint_recovery, part_features
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world


def blocks(
    F: int, rng: np.random.Generator, shift: int, drop: int | None = None
) -> tuple[np.ndarray, np.ndarray, list[dict[int, tuple]]]:
    """Grids of 12 x 12 cells: background 0, part 1 a rectangle, part 2 another (absent from image
    ``drop``); features one-hot plus a little noise, saliency 1 on the parts."""
    feats, sals, boxes = [], [], []
    for f in range(F):
        lab = np.zeros((12, 12), int)
        r0 = 2 + (f * shift) % 3
        lab[r0 : r0 + 3, 2:6] = 1
        if f != drop:
            lab[r0 + 4 : r0 + 6, 3:10] = 2
        feats.append(np.eye(3)[lab] + 0.01 * rng.normal(size=(12, 12, 3)))
        sals.append((lab > 0).astype(float))
        boxes.append({1: (r0, r0 + 2, 2, 5), 2: (r0 + 4, r0 + 5, 3, 9)})
    return np.stack(feats), np.stack(sals), boxes


class TestCopartSegments:
    def test_keypoints_are_cell_box_centres(self) -> None:
        feats, sals, boxes = blocks(4, np.random.default_rng(0), 1)
        res = copart_segments(feats, sals, patch=8, stride=4, cfg=CopartConfig(n_segments=2, n_foreground_segments=3))
        assert res.points.shape == (4, 2, 2) and res.visible.all()
        for f in range(4):
            want = []
            for r0, r1, c0, c1 in boxes[f].values():
                want.append([(c0 + c1) / 2 * 4 + 3.5, (r0 + r1) / 2 * 4 + 3.5])
            got = sorted(res.points[f].tolist())
            np.testing.assert_allclose(got, sorted(want), atol=1e-9)

    def test_absent_segment_is_missing(self) -> None:
        feats, sals, _ = blocks(4, np.random.default_rng(1), 1, drop=0)
        res = copart_segments(feats, sals, 8, 4, CopartConfig(n_segments=2, n_foreground_segments=3, vote_ratio=0.7))
        assert res.visible[1:].all() and res.visible[0].sum() == 1

    def test_unsalient_segments_are_not_foreground(self) -> None:
        feats, sals, _ = blocks(3, np.random.default_rng(2), 1)
        with pytest.raises(InputError, match="no salient segment"):
            copart_segments(np.asarray(feats), np.zeros_like(sals), 8, 4, CopartConfig(n_foreground_segments=3))

    def test_errors(self) -> None:
        feats, sals, _ = blocks(1, np.random.default_rng(0), 1)
        with pytest.raises(InputError, match="at least 2 images"):
            copart_segments(feats, sals, 8, 4, CopartConfig())
        with pytest.raises(InputError, match="saliency"):
            copart_segments(feats, sals[:, :5], 8, 4, CopartConfig())


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    root = tmp_path_factory.mktemp("copart") / "w"
    generate_world(SynthConfig(shapes=4, views=8, size=128, seed=7, families=["table", "shelf", "sofa", "stool"]), root)
    return load_scene(root)


class TestOracleAblation:
    def test_part_mask_features_recover_the_parts(self, world: Scene) -> None:
        """Issue target: for >= 80 % of visible parts, a keypoint within 5 % of the image size of the
        projected part anchor (one-hot part ids + noise 0.1, patch 4 / stride 2, K = number of parts)."""
        rng = np.random.default_rng(0)
        hits = total = 0.0
        for inst in world.truth.instances:
            ims = world.images_of(inst.id)
            f, s = part_features(world, ims, 4, 2, 0.1, rng)
            res = copart_segments(f, s, 4, 2, CopartConfig(n_segments=len(inst.parts)))
            share, n = keypoint_recovery(res.points, world, ims, 0.05 * world.size)
            hits += share * n
            total += n
        assert total > 50
        assert hits / total >= 0.8

    def test_stand_in_backbone_end_to_end(self, world: Scene) -> None:
        ims = world.images_of(0)
        imgs = [read_rgb(world.path(im.file)) for im in ims]
        masks = [read_mask(world.path(im.mask)) for im in ims]
        kp = keypoints_from_backbone(imgs, SilhouetteBackbone(), masks, CopartConfig(n_segments=6))
        assert kp.points.shape[0] == len(ims) and 2 <= kp.points.shape[1] <= 8
        vis = np.isfinite(kp.points).all(2)
        assert vis.mean() > 0.5
        # keypoints are box centres of foreground cells: nearly all lie on the silhouette grown by one
        # 8 px cell of the 224 px model input (4.6 px at 128 px)
        import cv2

        inside = []
        for f, m in enumerate(masks):
            grown = cv2.dilate(m.astype(np.uint8), np.ones((11, 11), np.uint8)).astype(bool)
            for u, v in kp.points[f][vis[f]]:
                inside.append(bool(grown[int(np.rint(v)), int(np.rint(u))]))
        assert np.mean(inside) >= 0.9


def test_oracle_part_features_need_object_images(world: Scene, tmp_path: Path) -> None:
    with pytest.raises(InputError):
        part_features(world, [], 4, 2, 0.1, np.random.default_rng(0))
