"""Reading images and masks from disk, with errors that name the file.

Images are decoded by Pillow into upright 8-bit RGB whatever their mode (grayscale, CMYK, palette, 16-bit,
alpha) and EXIF orientation (:func:`to_rgb`, shared with the downloader); too-small photos are refused.
An image with transparency (a cut-out: a product photo on a transparent background, a render's alpha)
also yields its opaque pixels as a mask (:func:`cutout_mask`), which the mask stage takes instead of
computing one.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from PIL import Image, ImageOps

from miner_core.errors import InputError


def read_mask(path: Path) -> NDArray[np.bool_]:
    """Read a mask PNG (object = nonzero) as (H, W) bool; raises InputError naming the file."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(path, "missing or not a readable image")
    return np.asarray(img > 127)


def _resized(arr: NDArray, size: tuple[int, int]) -> NDArray:
    """``arr`` (H, W[, C]) resized to ``size`` (W, H): area averaging when shrinking, bilinear when growing."""
    h, w = arr.shape[:2]
    interp = cv2.INTER_AREA if size[0] * size[1] <= w * h else cv2.INTER_LINEAR
    return np.asarray(cv2.resize(np.ascontiguousarray(arr), size, interpolation=interp))


def resize_image(img: NDArray[np.uint8], size: tuple[int, int]) -> NDArray[np.uint8]:
    """The (H, W, 3) uint8 image resized to ``size`` (W, H): area averaging when shrinking, bilinear when
    growing."""
    return np.asarray(_resized(img, size), np.uint8)


def resize_mask(mask: NDArray[np.bool_], size: tuple[int, int]) -> NDArray[np.bool_]:
    """The (H, W) bool ``mask`` resized to ``size`` (W, H): each new pixel is in the mask when at least half of
    it was (area averaging when shrinking, bilinear when growing)."""
    return np.asarray(_resized(mask.astype(np.float32), size) >= 0.5)


IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")


MIN_SIDE = 32  # a photo with a shorter side is skipped with its reason: nothing to segment or match


CUTOUT_LEVEL = 128  # alpha at or above it is the object (of 255)


_WIDE_MODES = ("I;16", "I;16B", "I;16L", "I;16N", "I", "F")  # one channel, more than 8 bits


def _has_alpha(im: Image.Image) -> bool:
    return im.mode in ("RGBA", "LA", "PA", "RGBa", "La") or ("transparency" in im.info and im.mode not in _WIDE_MODES)


def to_rgb(im: Image.Image) -> Image.Image:
    """A decoded Pillow image as 8-bit RGB, upright: the EXIF orientation applied; grayscale, CMYK and palette
    converted; 16- and 32-bit integer and float images scaled from their own range (Pillow's plain convert
    would clip them to 255); transparency composited on white."""
    im = ImageOps.exif_transpose(im) or im
    if im.mode in _WIDE_MODES:
        a = np.asarray(im, dtype=np.float64)
        hi = 65535.0 if im.mode.startswith("I;16") else max(float(a.max()), 1.0)
        if im.mode in ("I", "F") and a.max() <= 1.0:  # float images in [0, 1]
            hi = 1.0
        im = Image.fromarray(np.clip(np.round(a / hi * 255.0), 0, 255).astype(np.uint8), "L")
    if _has_alpha(im):
        rgba = im.convert("RGBA")
        bg = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(bg, rgba).convert("RGB")
    return im.convert("RGB")


def cutout_rgba(im: Image.Image) -> Image.Image | None:
    """The image as upright RGBA (EXIF orientation applied, as :func:`to_rgb` turns it) when it is a cut-out:
    it has transparency and some pixel's alpha is under ``CUTOUT_LEVEL`` of 255; None otherwise (an opaque
    image with an alpha channel cuts nothing out)."""
    if not _has_alpha(im):
        return None
    rgba = (ImageOps.exif_transpose(im) or im).convert("RGBA")
    a = np.asarray(rgba)[..., 3]
    return rgba if a.size and int(a.min()) < CUTOUT_LEVEL else None


def cutout_mask(im: Image.Image) -> NDArray[np.bool_] | None:
    """(H, W) bool, the pixels of a cut-out (:func:`cutout_rgba`) whose alpha is at least ``CUTOUT_LEVEL``;
    None when the image is none."""
    rgba = cutout_rgba(im)
    return None if rgba is None else np.asarray(np.asarray(rgba)[..., 3] >= CUTOUT_LEVEL)


def read_rgb(path: Path, min_side: int = MIN_SIDE) -> NDArray[np.uint8]:
    """Read an image file as (H, W, 3) uint8 RGB, upright (:func:`to_rgb`: EXIF orientation, any mode or bit
    depth); raises InputError naming the file when it cannot be decoded or its shorter side is under
    ``min_side`` pixels."""
    return _read(path, min_side, cutout=False)[0]


def read_image(path: Path, min_side: int = MIN_SIDE) -> tuple[NDArray[np.uint8], NDArray[np.bool_] | None]:
    """:func:`read_rgb`'s pixels and the image's :func:`cutout_mask` (None when it cuts nothing out)."""
    return _read(path, min_side, cutout=True)


def _read(path: Path, min_side: int, cutout: bool) -> tuple[NDArray[np.uint8], NDArray[np.bool_] | None]:
    """Decode ``path`` (:func:`read_rgb`), and its cut-out's mask only when ``cutout``."""
    path = Path(path)
    if not path.is_file() or path.stat().st_size == 0:
        raise InputError(path, "missing, empty or not a decodable image")
    try:
        with Image.open(path) as opened:
            opened.seek(0)  # the first frame of an animation
            opened.load()
            rgb = np.asarray(to_rgb(opened), dtype=np.uint8)
            cut = cutout_mask(opened) if cutout else None
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise InputError(path, f"not a decodable image ({type(e).__name__}: {e})") from None
    if min(rgb.shape[:2]) < min_side:
        raise InputError(path, f"too small: {rgb.shape[1]}x{rgb.shape[0]} px (minimum side {min_side})")
    return rgb, cut


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file as :func:`read_rgb` returns it (after the EXIF orientation), read
    from the header."""
    try:
        with Image.open(path) as im:
            w, h = im.size
            if im.getexif().get(0x0112, 1) in (5, 6, 7, 8):  # transposed or rotated by 90 degrees
                w, h = h, w
    except (OSError, ValueError, SyntaxError) as e:
        raise InputError(path, f"not a decodable image ({type(e).__name__}: {e})") from None
    return w, h


def list_images(folder: Path) -> list[Path]:
    """Image files directly in ``folder`` (sorted; hidden files ignored); InputError when it is not a folder."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder")
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and not p.name.startswith("."))


def masks_by_stem(images: list[Path], mask_dir: Path) -> list[Path]:
    """The mask of each image: ``mask_dir/<stem>.png`` (or any image extension); InputError naming the
    first image without one."""
    mask_dir = Path(mask_dir)
    if not mask_dir.is_dir():
        raise InputError(mask_dir, "mask folder not found")
    by_stem = {p.stem: p for p in list_images(mask_dir)}
    out = []
    for im in images:
        if im.stem not in by_stem:
            raise InputError(im, f"no mask named {im.stem}.png in {mask_dir}")
        out.append(by_stem[im.stem])
    return out
