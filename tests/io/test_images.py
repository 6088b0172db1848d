"""miner_core.io.images: real-photo decoding (EXIF orientation, every mode and bit depth, small photos)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from miner_core.errors import InputError
from miner_core.io.images import cutout_mask, image_size, read_image, read_rgb, resize_mask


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
    pm = prepare_masks(imgs, tmp_path / "run", "provided", {"folder": masks}, strict=False)
    reasons = {r["file"]: r["reason"] for r in pm.refused}
    assert sorted(p.name for p in pm.folder.iterdir()) == ["good.png"] and pm.sources == {"provided": 1}
    assert "too small" in reasons["tiny.png"] and "not a decodable image" in reasons["broken.jpg"]
    assert "empty" in reasons["empty.png"] and "nearly the whole image" in reasons["full.png"]


def _disc(w: int = 96, h: int = 64) -> np.ndarray:
    """(h, w) bool: a disc right of centre (so that a rotation shows)."""
    yy, xx = np.mgrid[:h, :w]
    return np.asarray((xx - 0.6 * w) ** 2 + (yy - 0.5 * h) ** 2 < (0.3 * h) ** 2)


class TestCutout:
    """An image's transparency is its mask: opaque (alpha >= 128) = object."""

    def test_rgba_alpha_is_the_mask_and_soft_edges_split_at_128(self, tmp_path: Path) -> None:
        d = _disc()
        alpha = np.where(d, 255, 0).astype(np.uint8)
        alpha[0, :4] = (127, 128, 1, 254)  # soft edge values either side of the level
        Image.fromarray(np.dstack([_gradient(96, 64), alpha]), "RGBA").save(tmp_path / "c.png")
        rgb, cut = read_image(tmp_path / "c.png")
        expected = d.copy()
        expected[0, :4] = (False, True, False, True)
        assert cut is not None and np.array_equal(cut, expected)
        assert np.array_equal(rgb, read_rgb(tmp_path / "c.png"))

    def test_opaque_alpha_and_plain_images_cut_nothing(self, tmp_path: Path) -> None:
        img = _gradient()
        Image.fromarray(np.dstack([img, np.full(img.shape[:2], 200, np.uint8)]), "RGBA").save(tmp_path / "o.png")
        Image.fromarray(img).save(tmp_path / "p.png")
        Image.fromarray(img).save(tmp_path / "j.jpg")
        assert all(read_image(tmp_path / n)[1] is None for n in ("o.png", "p.png", "j.jpg"))

    def test_grey_alpha_and_palette_transparency(self, tmp_path: Path) -> None:
        d = _disc()
        la = np.dstack([np.full(d.shape, 90, np.uint8), np.where(d, 255, 0).astype(np.uint8)])
        Image.fromarray(la, "LA").save(tmp_path / "la.png")
        pal = Image.fromarray(np.where(d, 1, 0).astype(np.uint8), "P")
        pal.putpalette([0, 0, 0, 200, 30, 30] + [0] * 762)
        pal.save(tmp_path / "p.png", transparency=0)  # palette index 0 transparent
        for name in ("la.png", "p.png"):
            with Image.open(tmp_path / name) as im:
                cut = cutout_mask(im)
            assert cut is not None and np.array_equal(cut, d), name

    def test_exif_orientation_turns_the_mask_with_the_pixels(self, tmp_path: Path) -> None:
        d = _disc()
        exif = Image.Exif()
        exif[0x0112] = 6  # shown rotated 90 degrees clockwise
        rgba = np.dstack([_gradient(96, 64), np.where(d, 255, 0).astype(np.uint8)])
        Image.fromarray(rgba, "RGBA").save(tmp_path / "r.png", exif=exif)
        rgb, cut = read_image(tmp_path / "r.png")
        assert cut is not None and rgb.shape[:2] == cut.shape == (96, 64)
        assert np.array_equal(cut, np.rot90(d, -1))


def _cutout_folder(root: Path) -> tuple[Path, np.ndarray]:
    """``root/images``: a cut-out (RGBA, the disc opaque) and an opaque photo of a dark box on grey."""
    imgs = root / "images"
    imgs.mkdir(parents=True)
    d = _disc()
    Image.fromarray(np.dstack([_gradient(96, 64), np.where(d, 255, 0).astype(np.uint8)]), "RGBA").save(imgs / "a.png")
    photo = np.full((64, 96, 3), 200, np.uint8)
    photo[16:48, 30:66] = (40, 60, 180)
    Image.fromarray(photo).save(imgs / "b.png")
    return imgs, d


class TestCutoutMasksStage:
    def test_a_folder_of_cutouts_needs_no_mask_model(self, tmp_path: Path) -> None:
        """u2net strictly, with no weights installed: the cut-out needs none, the opaque photo does."""
        from miner_core.errors import WeightsMissingError
        from miner_core.pipeline.mining import prepare_masks

        imgs, d = _cutout_folder(tmp_path)
        (imgs / "b.png").unlink()
        opts = {"weights_dir": tmp_path / "none", "model": tmp_path / "none.onnx", "device": "cpu"}
        pm = prepare_masks(imgs, tmp_path / "run", "u2net", opts, strict=True)
        assert pm.sources == {"alpha": 1} and pm.refused == [] and pm.fallbacks == []
        assert np.array_equal(np.asarray(Image.open(pm.folder / "a.png")) > 127, d)
        _cutout_folder(tmp_path / "two")
        with pytest.raises(WeightsMissingError):
            prepare_masks(tmp_path / "two" / "images", tmp_path / "run2", "u2net", opts, strict=True)

    def test_mixed_folder_and_switched_off(self, tmp_path: Path) -> None:
        from miner_core.pipeline.mining import prepare_masks

        imgs, d = _cutout_folder(tmp_path)
        pm = prepare_masks(imgs, tmp_path / "run", "grabcut", {}, strict=True)
        assert pm.sources == {"alpha": 1, "grabcut": 1}
        assert np.array_equal(np.asarray(Image.open(pm.folder / "a.png")) > 127, d)
        off = prepare_masks(imgs, tmp_path / "off", "grabcut", {}, strict=True, cutouts=False)
        assert off.sources == {"grabcut": 2}

    def test_unknown_method_fails_even_when_every_image_is_a_cutout(self, tmp_path: Path) -> None:
        from miner_core.errors import UnknownNameError
        from miner_core.pipeline.mining import prepare_masks

        imgs, _ = _cutout_folder(tmp_path)
        (imgs / "b.png").unlink()
        with pytest.raises(UnknownNameError, match="u2nett"):
            prepare_masks(imgs, tmp_path / "run", "u2nett", {}, strict=False)

    def test_collection_takes_cutouts_but_a_mask_folder_wins(self, tmp_path: Path) -> None:
        from miner_core.features.collection import load_collection

        imgs, d = _cutout_folder(tmp_path)
        box = np.zeros((64, 96), bool)
        box[10:20, 10:20] = True

        class Box:
            name = "box"

            def __call__(self, image: np.ndarray, file: str) -> np.ndarray:
                return box

        col = load_collection(imgs, masker=Box())
        assert col.names == ["a.png", "b.png"] and col.masks is not None
        assert np.array_equal(col.masks[0], d) and np.array_equal(col.masks[1], box)  # alpha, then the method's
        off = load_collection(imgs, masker=Box(), cutouts=False)
        assert off.masks is not None and all(np.array_equal(m, box) for m in off.masks)
        given = tmp_path / "given"
        given.mkdir()
        corner = np.zeros((64, 96), np.uint8)
        corner[40:60, 70:90] = 255
        for n in ("a", "b"):
            Image.fromarray(corner).save(given / f"{n}.png")
        col = load_collection(imgs, mask_dir=given)
        assert col.masks is not None and all(np.array_equal(m, corner > 0) for m in col.masks)


def test_resize_mask_keeps_the_pixels_at_least_half_covered() -> None:
    """Halving: a new pixel is in the mask when 2 or more of its 4 old pixels were (area averaging); doubling
    a block keeps it the block twice as large (bilinear at 0.5: the edge falls half-way between pixels)."""
    m = np.zeros((4, 6), bool)
    m[0, 0] = True  # 1 of 4: out
    m[0:2, 2] = True  # 2 of 4: in
    m[2:4, 4:6] = True  # 4 of 4: in
    np.testing.assert_array_equal(resize_mask(m, (3, 2)), [[False, True, False], [False, False, True]])
    block = np.zeros((8, 8), bool)
    block[2:6, 3:7] = True
    big = resize_mask(block, (16, 16))
    assert big.shape == (16, 16) and big.sum() == 64 and big[4:12, 6:14].all()
