"""Object-framed dense features: the crop follows the object, and points map back to each photo."""

from __future__ import annotations

import numpy as np

from miner_core.features.dense import object_features
from miner_core.features.preprocess import object_box
from miner_core.features.standin import SilhouetteBackbone


def photo(h: int, w: int, top: int, left: int) -> tuple[np.ndarray, np.ndarray]:
    """A grey photo with an L-shaped object (two rectangles) whose box starts at (top, left)."""
    img = np.full((h, w, 3), 90, np.uint8)
    m = np.zeros((h, w), bool)
    m[top : top + 60, left : left + 20] = True
    m[top + 40 : top + 60, left : left + 50] = True
    img[m] = (200, 40, 40)
    return img, m


class TestObjectFeatures:
    def test_the_crop_follows_the_object(self) -> None:
        # the same object at two places in photos of two sizes enters the backbone as the same crop
        bb = SilhouetteBackbone(patch_size=8, image_size=64)
        a, ma = photo(120, 160, 10, 20)
        b, mb = photo(200, 150, 90, 70)
        dense = object_features([a, b], bb, [ma, mb], -1, "key", 4, True, 0.1)
        assert dense.features.shape[:3] == (2, 15, 15) and dense.saliency is not None
        np.testing.assert_array_equal(dense.features[0], dense.features[1])
        np.testing.assert_array_equal(dense.masks[0], dense.masks[1])
        assert dense.boxes == [object_box(ma, 0.1), object_box(mb, 0.1)]

    def test_points_map_back_to_each_photo(self) -> None:
        bb = SilhouetteBackbone(patch_size=8, image_size=64)
        a, ma = photo(120, 160, 10, 20)
        b, mb = photo(200, 150, 90, 70)
        dense = object_features([a, b], bb, [ma, mb], -1, "key", 4, True, 0.1, saliency=False)
        assert dense.saliency is None
        # the crop's corner pixel centres and its centre land on the object box's, shifted with the object
        uv = np.array([[-0.5, -0.5], [63.5, 63.5], [31.5, 31.5]])
        for i, (top, left) in enumerate([(10, 20), (90, 70)]):
            bl, bt, side = dense.boxes[i]  # type: ignore[index]
            got = dense.to_original(i, uv)
            np.testing.assert_allclose(got[0], [bl - 0.5, bt - 0.5])
            np.testing.assert_allclose(got[1], [bl + side - 0.5, bt + side - 0.5])
            np.testing.assert_allclose(got[2], [left + 24.5, top + 29.5])  # the object's box centre (50 x 60 px)
            assert abs(dense.cell_side(i) - 4 * side / 64) < 1e-12
        np.testing.assert_allclose(dense.to_original(1, uv) - dense.to_original(0, uv), [[50, 80]] * 3)

    def test_centre_crops_without_object_framing(self) -> None:
        bb = SilhouetteBackbone(patch_size=8, image_size=64)
        a, ma = photo(128, 64, 10, 5)
        dense = object_features([a], bb, [ma], -1, "key", 8, False, 0.1)
        assert dense.boxes is None
        # the shorter side (64) is the crop: model pixels are photo pixels, offset by the centred 32 rows
        np.testing.assert_allclose(dense.to_original(0, np.array([[0.0, 0.0]])), [[0.0, 32.0]])
        assert dense.cell_side(0) == 8.0
