"""miner_core.io.images: real-photo decoding (EXIF orientation, every mode and bit depth, small photos)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from miner_core.errors import InputError
from miner_core.io.images import image_size, read_rgb


def _gradient(w: int = 80, h: int = 48) -> np.ndarray:
    """An RGB image whose red channel grows left to right and green top to bottom (orientation visible)."""
    x = np.linspace(0, 255, w)[None, :].repeat(h, 0)
    y = np.linspace(0, 255, h)[:, None].repeat(w, 1)
    return np.stack([x, y, np.full((h, w), 128.0)], -1).round().astype(np.uint8)


class TestModes:
    def test_rgb_png_round_trip(self, tmp_path: Path) -> None:
        img = _gradient()
        Image.fromarray(img).save(tmp_path / "a.png")
        assert np.array_equal(read_rgb(tmp_path / "a.png"), img)

    def test_grayscale(self, tmp_path: Path) -> None:
        g = _gradient()[..., 0]
        Image.fromarray(g, "L").save(tmp_path / "g.png")
        out = read_rgb(tmp_path / "g.png")
        assert out.shape == (48, 80, 3) and all(np.array_equal(out[..., c], g) for c in range(3))

    def test_16_bit_scaled_not_clipped(self, tmp_path: Path) -> None:
        g16 = (np.linspace(0, 65535, 80)[None, :].repeat(48, 0)).astype(np.uint16)
        Image.fromarray(g16).save(tmp_path / "d.png")  # a 16-bit grayscale PNG (mode I;16)
        assert Image.open(tmp_path / "d.png").mode.startswith("I")
        out = read_rgb(tmp_path / "d.png")
        np.testing.assert_allclose(out[0, :, 0], np.round(g16[0] / 65535 * 255), atol=1)
        assert out[..., 0].max() == 255 and out[..., 0].min() == 0  # a plain convert would saturate at 255

    def test_palette_and_transparency(self, tmp_path: Path) -> None:
        img = _gradient()
        Image.fromarray(img).quantize(64).save(tmp_path / "p.png")
        out = read_rgb(tmp_path / "p.png")
        assert np.abs(out.astype(int) - img).mean() < 8  # palette quantisation error only
        rgba = np.dstack([img, np.where(np.arange(80)[None, :].repeat(48, 0) < 40, 0, 255).astype(np.uint8)])
        Image.fromarray(rgba, "RGBA").save(tmp_path / "t.png")
        out = read_rgb(tmp_path / "t.png")
        assert (out[:, :40] == 255).all() and np.array_equal(out[:, 40:], img[:, 40:])  # composited on white

    def test_cmyk_jpeg(self, tmp_path: Path) -> None:
        img = _gradient()
        Image.fromarray(img).convert("CMYK").save(tmp_path / "c.jpg", quality=95)
        out = read_rgb(tmp_path / "c.jpg")
        assert out.shape == img.shape and np.abs(out.astype(int) - img).mean() < 6


class TestOrientation:
    @pytest.mark.parametrize("orientation", [3, 6, 8])
    def test_exif_orientation_applied(self, tmp_path: Path, orientation: int) -> None:
        img = _gradient()
        exif = Image.Exif()
        exif[0x0112] = orientation
        Image.fromarray(img).save(tmp_path / "o.jpg", quality=98, exif=exif)
        out = read_rgb(tmp_path / "o.jpg")
        # what a viewer shows: 3 = rotated 180, 6 = rotated 90 clockwise, 8 = 90 counter-clockwise
        expected = {3: np.rot90(img, 2), 6: np.rot90(img, -1), 8: np.rot90(img, 1)}[orientation]
        assert out.shape == expected.shape
        assert np.abs(out.astype(int) - expected).mean() < 3
        assert image_size(tmp_path / "o.jpg") == (out.shape[1], out.shape[0])


class TestRefused:
    def test_too_small(self, tmp_path: Path) -> None:
        Image.fromarray(_gradient(40, 20)).save(tmp_path / "s.png")
        with pytest.raises(InputError, match=r"s\.png: too small: 40x20 px"):
            read_rgb(tmp_path / "s.png")

    def test_not_an_image_and_empty(self, tmp_path: Path) -> None:
        (tmp_path / "x.jpg").write_bytes(b"hello")
        with pytest.raises(InputError, match=r"x\.jpg: not a decodable image"):
            read_rgb(tmp_path / "x.jpg")
        (tmp_path / "e.jpg").write_bytes(b"")
        with pytest.raises(InputError, match=r"e\.jpg: missing, empty"):
            read_rgb(tmp_path / "e.jpg")


def test_bad_photos_are_skipped_with_reasons_not_fatal(tmp_path: Path) -> None:
    """A folder with a good photo beside a tiny one, a corrupt one, and ones whose masks are empty or full:
    the masks stage refuses each bad one with its reason and keeps the good one."""
    from miner_core.pipeline.mining import prepare_masks

    imgs, masks = tmp_path / "images", tmp_path / "given"
    imgs.mkdir()
    masks.mkdir()
    good = _gradient(96, 64)
    for name in ("good", "empty", "full"):
        Image.fromarray(good).save(imgs / f"{name}.png")
    Image.fromarray(good[:20, :20]).save(imgs / "tiny.png")
    (imgs / "broken.jpg").write_bytes(b"\xff\xd8\xff not really")
    m = np.zeros((64, 96), np.uint8)
    m[16:48, 24:72] = 255
    for name, arr in (("good", m), ("empty", np.zeros_like(m)), ("full", np.full_like(m, 255))):
        Image.fromarray(arr).save(masks / f"{name}.png")
    out, refused, _ = prepare_masks(imgs, tmp_path / "run", "provided", {"folder": masks}, strict=False)
    reasons = {r["file"]: r["reason"] for r in refused}
    assert sorted(p.name for p in out.iterdir()) == ["good.png"]
    assert "too small" in reasons["tiny.png"] and "not a decodable image" in reasons["broken.jpg"]
    assert "empty" in reasons["empty.png"] and "nearly the whole image" in reasons["full.png"]
