"""The weights-free stand-in backbone and augmentation-pooled embeddings (paper Eq. 1)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from miner_core.errors import InputError
from miner_core.features.collection import load_collection
from miner_core.features.embed import Embeddings, embed_arrays, embed_folder, pool
from miner_core.features.preprocess import to_tensor
from miner_core.features.standin import SilhouetteBackbone, dense_descriptor, silhouette_descriptor


def chair_mask(size: int = 224, scale: float = 1.0) -> np.ndarray:
    m = np.zeros((size, size), np.uint8)
    c = size // 2
    s = scale
    cv2.rectangle(m, (int(c - 40 * s), int(c - 60 * s)), (int(c - 28 * s), int(c + 50 * s)), 1, -1)  # back
    cv2.rectangle(m, (int(c - 40 * s), int(c)), (int(c + 40 * s), int(c + 10 * s)), 1, -1)  # seat
    cv2.rectangle(m, (int(c + 30 * s), int(c)), (int(c + 38 * s), int(c + 50 * s)), 1, -1)  # leg
    return m.astype(bool)


def textured(mask: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.integers(0, 256, (*mask.shape, 3), dtype=np.uint8)
    return img


class TestSilhouetteBackbone:
    def test_texture_and_background_invariant(self) -> None:
        m = chair_mask()
        bb = SilhouetteBackbone()
        a = bb.cls_features(to_tensor([textured(m, 0)], [m]))
        b = bb.cls_features(to_tensor([textured(m, 1)], [m]))
        assert a.shape == (1, 128)
        torch.testing.assert_close(a, b)

    def test_scale_changes_little_shape_changes_more(self) -> None:
        d1 = silhouette_descriptor(chair_mask())
        d2 = silhouette_descriptor(chair_mask(scale=0.7))
        disk = np.zeros((224, 224), np.uint8)
        cv2.circle(disk, (112, 112), 50, 1, -1)
        d3 = silhouette_descriptor(disk.astype(bool))
        assert np.linalg.norm(d1 - d2) < 0.5 * np.linalg.norm(d1 - d3)

    def test_empty_mask_gives_zeros(self) -> None:
        assert not silhouette_descriptor(np.zeros((32, 32), bool)).any()

    def test_dense_grid_and_saliency(self) -> None:
        m = chair_mask()
        bb = SilhouetteBackbone()
        x = to_tensor([textured(m, 0)], [m])
        d = bb.dense_features(x, stride=4)
        assert d.shape == (1, (224 - 8) // 4 + 1, (224 - 8) // 4 + 1, 8)
        sal = bb.cls_saliency(x, stride=8)
        # saliency is the foreground fraction of each 8 x 8 cell
        expected = m.reshape(28, 8, 28, 8).mean(axis=(1, 3))
        np.testing.assert_allclose(sal[0].numpy(), expected, atol=1e-6)
        np.testing.assert_allclose(dense_descriptor(m, 8, 8)[..., 3], expected, atol=1e-9)

    def test_bad_stride(self) -> None:
        with pytest.raises(InputError, match="stride"):
            SilhouetteBackbone().dense_features(torch.zeros(1, 3, 224, 224), stride=3)


class TestPool:
    def test_max_mean_min(self) -> None:
        f = torch.tensor([[1.0, -2.0], [3.0, 0.0], [2.0, 5.0]])
        torch.testing.assert_close(pool(f), torch.tensor([3.0, 5.0, 2.0, 1.0, 1.0, -2.0]))


class TestEmbedArrays:
    def test_no_augmentation_repeats_the_feature(self) -> None:
        m = chair_mask()
        img = textured(m, 3)
        z = embed_arrays([img], SilhouetteBackbone(), 0, [m])
        f = SilhouetteBackbone().cls_features(to_tensor([img], [m]))[0].numpy()
        assert z.shape == (1, 384)
        np.testing.assert_allclose(z[0], np.concatenate([f, f, f]), rtol=1e-6)

    def test_augmented_shape_order_and_determinism(self) -> None:
        m = chair_mask()
        imgs = [textured(m, i) for i in range(3)]
        bb = SilhouetteBackbone()
        a = embed_arrays(imgs, bb, 4, [m] * 3, seed=7, batch_size=5)
        b = embed_arrays(imgs, bb, 4, [m] * 3, seed=7, batch_size=2)
        c = embed_arrays(imgs, bb, 4, [m] * 3, seed=8)
        assert a.shape == (3, 384)
        np.testing.assert_array_equal(a, b)  # batching does not change results
        assert not np.array_equal(a, c)
        D = 128
        assert np.all(a[:, :D] >= a[:, D : 2 * D] - 1e-6) and np.all(a[:, D : 2 * D] >= a[:, 2 * D :] - 1e-6)

    def test_negative_augmentations(self) -> None:
        with pytest.raises(InputError, match="augmentations"):
            embed_arrays([np.zeros((8, 8, 3), np.uint8)], SilhouetteBackbone(), -1)


def write_folder(tmp_path: Path, n: int = 3) -> tuple[Path, Path]:
    img_dir, mask_dir = tmp_path / "images", tmp_path / "masks"
    img_dir.mkdir()
    mask_dir.mkdir()
    for i in range(n):
        m = chair_mask(160)
        cv2.imwrite(str(img_dir / f"im{i}.jpg"), textured(m, i))
        cv2.imwrite(str(mask_dir / f"im{i}.png"), m.astype(np.uint8) * 255)
    return img_dir, mask_dir


class TestEmbedFolder:
    def test_corrupt_and_mismatched_images_are_skipped(self, tmp_path: Path) -> None:
        img_dir, mask_dir = write_folder(tmp_path)
        (img_dir / "broken.jpg").write_bytes(b"not a jpeg")
        cv2.imwrite(str(img_dir / "nomask.png"), np.zeros((160, 160, 3), np.uint8))
        noise = np.random.default_rng(99).integers(0, 256, (160, 160, 3), dtype=np.uint8)  # no copy of another
        cv2.imwrite(str(img_dir / "small.png"), noise)
        cv2.imwrite(str(mask_dir / "small.png"), np.zeros((80, 80), np.uint8))
        emb = embed_folder(img_dir, SilhouetteBackbone(), 2, mask_dir)
        assert emb.names == ["im0.jpg", "im1.jpg", "im2.jpg"]
        reasons = dict(emb.skipped)
        assert set(reasons) == {"broken.jpg", "nomask.png", "small.png"}
        assert "decodable" in reasons["broken.jpg"]
        assert "no mask named nomask.png" in reasons["nomask.png"]
        assert "80x80" in reasons["small.png"]

    def test_empty_mask_is_refused_with_reason(self, tmp_path: Path) -> None:
        img_dir, mask_dir = write_folder(tmp_path, 2)
        cv2.imwrite(str(mask_dir / "im1.png"), np.zeros((160, 160), np.uint8))
        col = load_collection(img_dir, mask_dir)
        assert col.names == ["im0.jpg"] and "empty" in dict(col.skipped)["im1.jpg"]

    def test_save_load_roundtrip(self, tmp_path: Path) -> None:
        img_dir, mask_dir = write_folder(tmp_path, 2)
        (img_dir / "broken.jpg").write_bytes(b"")
        emb = embed_folder(img_dir, SilhouetteBackbone(), 0, mask_dir)
        emb.save(tmp_path / "e.npz")
        back = Embeddings.load(tmp_path / "e.npz")
        assert back.names == emb.names and back.skipped == emb.skipped
        np.testing.assert_array_equal(back.embeddings, emb.embeddings)

    def test_no_usable_image(self, tmp_path: Path) -> None:
        (tmp_path / "a.jpg").write_bytes(b"x")
        with pytest.raises(InputError, match="no usable image"):
            embed_folder(tmp_path, SilhouetteBackbone(), 0)

    def test_not_an_embeddings_file(self, tmp_path: Path) -> None:
        np.savez(tmp_path / "x.npz", other=np.zeros(3))
        with pytest.raises(InputError, match=r"x\.npz"):
            Embeddings.load(tmp_path / "x.npz")
