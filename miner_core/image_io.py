"""Reading images and masks from disk, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError


def read_mask(path: Path) -> NDArray[np.bool_]:
    """Read a mask PNG (object = nonzero) as (H, W) bool; raises InputError naming the file."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise InputError(path, "missing or not a readable image")
    return np.asarray(img > 127)


IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".webp", ".bmp", ".tif", ".tiff")


def read_rgb(path: Path) -> NDArray[np.uint8]:
    """Read an image file as (H, W, 3) uint8 RGB; raises InputError naming the file when it cannot be decoded."""
    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else None
    img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None and data.size else None
    if img is None:
        raise InputError(path, "missing, empty or not a decodable image")
    return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))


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
