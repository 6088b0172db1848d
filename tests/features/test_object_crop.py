"""Object-centred crops for the co-part stage: the box, the crop and the map back (closed forms)."""

from __future__ import annotations

import numpy as np

from miner_core.features.preprocess import MEAN_RGB_U8, box_to_original, crop_box, object_box


def test_box_is_square_centred_with_margin() -> None:
    m = np.zeros((100, 300), bool)
    m[40:60, 100:180] = True  # 80 x 20 px
    left, top, side = object_box(m, margin=0.1)
    assert side == 96  # 80 * 1.2
    assert (left + side / 2, top + side / 2) == (140.0, 50.0)  # the bounding box's centre (edge coordinates)
    assert object_box(np.zeros((100, 300), bool)) == (0, -100, 300)


def test_crop_pads_outside_the_photo_and_maps_back() -> None:
    img = np.zeros((50, 80, 3), np.uint8)
    img[..., 0] = np.arange(80)[None, :]
    box = (60, -10, 40)  # leaves the photo on the right and at the top
    out = crop_box(img, box, 40)  # side == size: no resampling, exact pixels
    assert out.shape == (40, 40, 3)
    assert (out[:10] == MEAN_RGB_U8).all() and (out[:, 20:] == MEAN_RGB_U8).all()
    np.testing.assert_array_equal(out[10:, :20, 0], np.broadcast_to(np.arange(60, 80), (30, 20)))
    m = crop_box(np.ones((50, 80), bool), box, 20, nearest=True)
    assert m.dtype == bool and m[:5].sum() == 0 and m[5:, :10].all()
    # model pixel -> original pixel: the box's edges map to its edges, pixel centres scale by side / size
    uv = np.array([[-0.5, -0.5], [19.5, 19.5], [0.0, 0.0]])
    np.testing.assert_allclose(box_to_original(uv, box, 20), [[59.5, -10.5], [99.5, 29.5], [60.5, -9.5]])
