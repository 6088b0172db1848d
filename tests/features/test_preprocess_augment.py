"""Preprocessing (resize + centre crop, exact masking, ImageNet normalisation) and seeded augmentations."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from miner_core.errors import InputError
from miner_core.features.augment import AugmentConfig, augment, colour_jitter
from miner_core.features.preprocess import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    crop_frame,
    resize_crop,
    to_original,
    to_tensor,
)

GEOMETRY_ONLY = AugmentConfig(brightness=0, contrast=0, saturation=0, hue=0)


class TestResizeCrop:
    def test_model_size_is_not_resampled(self) -> None:
        img = np.random.default_rng(0).integers(0, 255, (224, 224, 3), dtype=np.uint8)
        assert resize_crop(img, 224) is img

    def test_shorter_side_and_centre_crop(self) -> None:
        img = np.zeros((200, 300, 3), np.uint8)
        img[:, 150:] = 255  # right half white
        out = resize_crop(img, 100)
        assert out.shape == (100, 100, 3)
        # 200x300 -> 100x150, crop columns 25..124: the white half starts at column 75 - 25 = 50
        assert out[:, :49].max() == 0 and out[:, 51:].min() == 255

    def test_frame_maps_back(self) -> None:
        # a dot at original (x, y) = (210, 60) lands where to_original says it does
        img = np.zeros((200, 300), np.uint8)
        cv2.circle(img, (210, 60), 6, 255, -1)
        out = resize_crop(img, 100).astype(np.float64)
        ys, xs = np.nonzero(out > 0)
        w = out[ys, xs]
        uv = np.array([[np.sum(xs * w) / w.sum(), np.sum(ys * w) / w.sum()]])
        back = to_original(uv, 200, 300, 100)[0]
        assert np.hypot(*(back - [210, 60])) < 0.6
        assert crop_frame(200, 300, 100) == (0.5, 0.5, 25.0, 0.0)

    def test_mask_stays_boolean(self) -> None:
        m = np.zeros((50, 80), bool)
        m[10:40, 30:50] = True
        out = resize_crop(m, 32, nearest=True)
        assert out.dtype == bool and out.shape == (32, 32) and out.any()


class TestToTensor:
    def test_imagenet_normalisation(self) -> None:
        img = np.full((8, 8, 3), 200, np.uint8)
        x = to_tensor([img])
        assert x.shape == (1, 3, 8, 8)
        expected = (200 / 255 - IMAGENET_MEAN) / IMAGENET_STD
        np.testing.assert_allclose(x[0, :, 0, 0].numpy(), expected, rtol=1e-6)

    def test_exact_masking(self) -> None:
        rng = np.random.default_rng(1)
        img = rng.integers(0, 256, (16, 16, 3), dtype=np.uint8)
        m = np.zeros((16, 16), bool)
        m[4:12, 4:12] = True
        x = to_tensor([img], [m])[0].numpy()
        assert np.all(x[:, ~m] == 0.0)
        assert np.all((x[:, m] != 0).any(axis=0))  # no uint8 colour normalises to exactly 0

    def test_mask_size_mismatch(self) -> None:
        with pytest.raises(InputError, match="does not match"):
            to_tensor([np.zeros((8, 8, 3), np.uint8)], [np.zeros((4, 4), bool)])

    def test_lookup_equals_the_float64_formula(self) -> None:
        # every uint8 level in every channel, and a masked image: bit for bit the float64 formula in float32
        levels = np.arange(256, dtype=np.uint8)
        img = np.stack([levels.reshape(16, 16), levels[::-1].reshape(16, 16), np.roll(levels, 7).reshape(16, 16)], -1)
        m = np.random.default_rng(2).random((16, 16)) < 0.5
        ref = ((np.stack([img, img]).astype(np.float64) / 255.0 - IMAGENET_MEAN) / IMAGENET_STD).astype(np.float32)
        ref[1][~m] = 0.0
        got = to_tensor([img, img], [None, m]).numpy()
        np.testing.assert_array_equal(got, ref.transpose(0, 3, 1, 2))

    def test_mask_count_mismatch(self) -> None:
        with pytest.raises(InputError, match="2 masks for 1 images"):
            to_tensor([np.zeros((8, 8, 3), np.uint8)], [None, None])


class TestAugment:
    def test_seeded(self) -> None:
        img = np.random.default_rng(0).integers(0, 255, (64, 64, 3), dtype=np.uint8)
        a, _ = augment(img, None, np.random.default_rng(5))
        b, _ = augment(img, None, np.random.default_rng(5))
        c, _ = augment(img, None, np.random.default_rng(6))
        assert np.array_equal(a, b) and not np.array_equal(a, c)

    def test_rotation_moves_the_mask_like_the_closed_form(self) -> None:
        cfg = AugmentConfig(brightness=0, contrast=0, saturation=0, hue=0, rotation_deg=30, perspective=0)
        m = np.zeros((101, 101), bool)
        m[20:35, 60:80] = True
        img = np.where(m[..., None], 255, 0).astype(np.uint8).repeat(3, axis=2)
        rng = np.random.default_rng(3)
        angle = np.random.default_rng(3).uniform(-30, 30)  # the first draw is the angle
        out, mo = augment(img, m, rng, cfg)
        assert mo is not None
        ys, xs = np.nonzero(m)
        A = cv2.getRotationMatrix2D((50.0, 50.0), angle, 1)
        expected = A @ np.array([xs.mean(), ys.mean(), 1.0])
        ys2, xs2 = np.nonzero(mo)
        assert np.hypot(xs2.mean() - expected[0], ys2.mean() - expected[1]) < 1.0
        # image and mask warped together: object pixels inside the warped mask
        assert out[mo].mean() > 200 and out[~mo].mean() < 60

    def test_geometry_only_keeps_colours(self) -> None:
        img = np.full((32, 32, 3), (10, 200, 90), np.uint8)
        out, _ = augment(img, None, np.random.default_rng(0), GEOMETRY_ONLY)
        assert np.array_equal(out[16, 16], img[16, 16])

    def test_colour_jitter_changes_colours_only(self) -> None:
        img = np.random.default_rng(2).integers(0, 255, (20, 20, 3), dtype=np.uint8)
        out = colour_jitter(img, np.random.default_rng(0), AugmentConfig())
        assert out.shape == img.shape and out.dtype == np.uint8 and not np.array_equal(out, img)
