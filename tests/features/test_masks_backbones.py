"""Mask methods (provided, grabcut, saliency, isnet through onnxruntime) and the backbone registry's
fallback policy."""

from __future__ import annotations

import logging
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from miner_core.errors import InputError, UnknownNameError, WeightsMissingError
from miner_core.features.backbones import BACKBONES, resolve_backbone
from miner_core.features.masks import (
    MASKERS,
    GrabCutMasks,
    ISNetMasks,
    ProvidedMasks,
    SaliencyMasks,
    check_mask,
    compute_mask,
    make_masker,
    resolve_masker,
)
from miner_core.metrics.cameras import silhouette_iou


def disk_image(size: int = 96, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """A textured red disk on a textured blue background, and its mask."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size]
    m = (xx - size * 0.55) ** 2 + (yy - size * 0.5) ** 2 < (size * 0.28) ** 2
    img = np.empty((size, size, 3), np.uint8)
    img[...] = (30, 60, 170)
    img[m] = (200, 40, 30)
    img = np.clip(img.astype(int) + rng.integers(-20, 20, img.shape), 0, 255).astype(np.uint8)
    return img, m


class TestCheckMask:
    def test_empty_and_full_are_refused(self) -> None:
        assert "empty" in str(check_mask(np.zeros((10, 10), bool)))
        assert "whole image" in str(check_mask(np.ones((10, 10), bool)))
        m = np.zeros((10, 10), bool)
        m[2:6, 2:6] = True
        assert check_mask(m) is None

    def test_compute_mask_records_the_reason(self) -> None:
        class Empty:
            name = "empty"

            def __call__(self, image: np.ndarray, file: str) -> np.ndarray:
                return np.zeros(image.shape[:2], bool)

        out = compute_mask(Empty(), np.zeros((8, 8, 3), np.uint8), "a.jpg")
        assert out.mask is None and "empty" in str(out.reason)


class TestProvided:
    def test_reads_by_stem_and_checks_size(self, tmp_path: Path) -> None:
        img, m = disk_image()
        cv2.imwrite(str(tmp_path / "a.png"), m.astype(np.uint8) * 255)
        cv2.imwrite(str(tmp_path / "b.png"), np.zeros((10, 10), np.uint8))
        pm = ProvidedMasks(tmp_path)
        assert np.array_equal(pm(img, "a.jpg"), m)
        with pytest.raises(InputError, match=r"b\.png.*10x10"):
            pm(img, "b.jpg")
        with pytest.raises(InputError, match=r"c\.jpg.*no mask named c\.png"):
            pm(img, "c.jpg")

    def test_needs_a_folder(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match="mask folder"):
            ProvidedMasks(tmp_path / "nope")


class TestGrabCut:
    def test_segments_a_contrasting_object(self) -> None:
        img, m = disk_image()
        got = GrabCutMasks()(img, "disk.png")
        assert silhouette_iou(got, m) >= 0.9


class TestSaliency:
    def test_refines_a_coarse_saliency_map(self) -> None:
        img, m = disk_image(112)

        class CoarseSaliency:
            """A backbone double whose CLS saliency is the object's 14 x 14 block average (a ViT/8 grid)."""

            name, patch_size, image_size = "coarse", 8, 112

            def cls_saliency(self, x: torch.Tensor, stride: int | None = None) -> torch.Tensor:
                return torch.from_numpy(m.reshape(14, 8, 14, 8).mean(axis=(1, 3)))[None].float()

        got = SaliencyMasks(CoarseSaliency())(img, "disk.png")
        assert silhouette_iou(got, m) >= 0.9


def tiny_isnet(path: Path, w: np.ndarray, b: float) -> None:
    """An ONNX model with IS-Net's interface: (1, 3, 1024, 1024) -> sigmoid(1x1 conv) (1, 1, 1024, 1024)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    graph = helper.make_graph(
        [helper.make_node("Conv", ["input", "w", "b"], ["z"]), helper.make_node("Sigmoid", ["z"], ["output"])],
        "tiny_isnet",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, [1, 3, 1024, 1024])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT, [1, 1, 1024, 1024])],
        [
            numpy_helper.from_array(w.reshape(1, 3, 1, 1).astype(np.float32), "w"),
            numpy_helper.from_array(np.array([b], np.float32), "b"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.save(model, str(path))


class TestISNet:
    def test_matches_the_reference_preprocessing(self, tmp_path: Path) -> None:
        w, b = np.array([4.0, -1.0, -3.0]), 0.2
        tiny_isnet(tmp_path / "isnet.onnx", w, b)
        img, m = disk_image(80)
        net = ISNetMasks(tmp_path / "isnet.onnx")
        prob = net.predict(img)
        # reference: rembg's DIS preprocessing, the same conv in numpy, min-max, resize back
        x = cv2.resize(img, (1024, 1024), interpolation=cv2.INTER_LINEAR).astype(np.float64)
        x = x / x.max() - np.array([0.485, 0.456, 0.406])
        ref = 1 / (1 + np.exp(-(x @ w + b)))
        ref = (ref - ref.min()) / (ref.max() - ref.min())
        ref = cv2.resize(ref.astype(np.float32), (80, 80), interpolation=cv2.INTER_LINEAR)
        np.testing.assert_allclose(prob, ref, atol=1e-4)
        assert silhouette_iou(net(img, "disk.png"), m) >= 0.9  # red minus blue separates the disk

    def test_missing_model_falls_back_to_grabcut_recorded(
        self, tmp_path: Path, caplog: pytest.LogCaptureFixture
    ) -> None:
        with pytest.raises(WeightsMissingError, match="SHAPEMINER_ISNET_MODEL"):
            ISNetMasks(tmp_path / "none.onnx")
        with caplog.at_level(logging.WARNING):
            r = resolve_masker("isnet", model=tmp_path / "none.onnx")
        assert r.masker.name == "grabcut" and r.fallback is not None
        assert r.fallback.requested == "isnet" and "none.onnx" in r.fallback.reason
        assert "falling back to grabcut" in caplog.text
        with pytest.raises(WeightsMissingError):
            resolve_masker("isnet", strict=True, model=tmp_path / "none.onnx")

    def test_corrupt_model(self, tmp_path: Path) -> None:
        (tmp_path / "bad.onnx").write_bytes(b"not onnx")
        with pytest.raises(InputError, match=r"bad\.onnx"):
            ISNetMasks(tmp_path / "bad.onnx")


def test_mask_registry() -> None:
    names = ["grabcut", "isnet", "isnet-medium", "isnet-small", "provided", "saliency", "u2net", "u2netp"]
    assert MASKERS.names() == names
    with pytest.raises(UnknownNameError, match="valid names: " + ", ".join(names)):
        make_masker("rembg")


class TestBackboneRegistry:
    def test_names(self) -> None:
        assert BACKBONES.names() == sorted(
            ["dino_vits8", "dino_vits16", "dino_vitb8", "dino_vitb16", "dinov2_vits14", "dinov2_vitb14",
             "dinov2_vits14_focus", "silhouette"]
        )
        with pytest.raises(UnknownNameError, match="silhouette"):
            resolve_backbone("resnet50")

    def test_missing_weights_fall_back_recorded(
        self, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
    ) -> None:
        monkeypatch.setattr(torch.hub, "_hub_dir", None)  # undone afterwards: TORCH_HOME decides again
        monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
        with caplog.at_level(logging.WARNING):
            r = resolve_backbone("dino_vitb16", weights_dir=tmp_path, allow_download=False)
        assert r.backbone.name == "silhouette" and r.fallback is not None
        assert r.fallback.requested == "dino_vitb16" and "dino_vitbase16_pretrain.pth" in r.fallback.reason
        assert "falling back to silhouette" in caplog.text
        with pytest.raises(WeightsMissingError, match=r"dino_vitbase16_pretrain\.pth"):
            resolve_backbone("dino_vitb16", weights_dir=tmp_path, allow_download=False, strict=True)

    def test_stand_in_needs_no_weights(self) -> None:
        r = resolve_backbone("silhouette", strict=True)
        assert r.fallback is None and r.backbone.name == "silhouette"
