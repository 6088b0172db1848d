"""A folder read for the features stage (`miner_core.features.collection`): near duplicates of a photograph
(the same photo resized, re-encoded, recoloured) are skipped with the kept photo's name, while distinct views
of one object, even neighbouring ones, are all kept (middlebury-dino photographs)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from miner_core.bench.real import dino_set
from miner_core.features.collection import load_collection

VIEWS = ("dino0002", "dino0006", "dino0032")  # dino0006 is the view nearest to dino0002 by perceptual hash


@pytest.fixture()
def folder(tmp_path: Path) -> Path:
    src = dino_set() / "images"
    for v in VIEWS:
        shutil.copy(src / f"{v}.png", tmp_path / f"{v}.png")
    im = Image.open(src / "dino0002.png").convert("RGB")
    im.resize((im.width * 4, im.height * 4), Image.Resampling.LANCZOS).save(tmp_path / "z_large.jpg", quality=85)
    im.convert("CMYK").save(tmp_path / "y_cmyk.jpg")
    return tmp_path


def test_near_duplicates_are_skipped_the_largest_copy_kept(folder: Path) -> None:
    col = load_collection(folder)
    assert col.names == ["dino0006.png", "dino0032.png", "z_large.jpg"]
    assert col.images[2].shape == (768, 1024, 3)  # the 1280 x 960 copy, shrunk to FEATURES_MAX_SIDE
    assert [n for n, _ in col.skipped] == ["dino0002.png", "y_cmyk.jpg"]
    reason = "a near duplicate of z_large.jpg (perceptual hashes within 4 bits)"
    assert [r for _, r in col.skipped] == [reason, reason]


def test_duplicates_kept_when_asked(folder: Path) -> None:
    col = load_collection(folder, near_duplicate_bits=None)
    assert sorted(col.names) == sorted([*(f"{v}.png" for v in VIEWS), "y_cmyk.jpg", "z_large.jpg"]) and not col.skipped


def test_large_photos_and_their_masks_are_shrunk_alike(tmp_path: Path) -> None:
    """A 3000 x 2000 photo with its mask comes in at 1024 x 683, the mask covering the same share of it and
    lying where the object lies; photos at or under the limit stay as they are."""
    src = dino_set()
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    photo = Image.open(src / "images" / "dino0032.png").convert("RGB")
    mask = Image.open(src / "masks" / "dino0032.png").convert("L")
    photo.resize((3000, 2000), Image.Resampling.BICUBIC).save(tmp_path / "images" / "big.jpg", quality=90)
    mask.resize((3000, 2000), Image.Resampling.NEAREST).save(tmp_path / "masks" / "big.png")
    shutil.copy(src / "images" / "dino0006.png", tmp_path / "images" / "small.png")
    shutil.copy(src / "masks" / "dino0006.png", tmp_path / "masks" / "small.png")
    col = load_collection(tmp_path / "images", tmp_path / "masks")
    assert col.names == ["big.jpg", "small.png"] and col.masks is not None
    assert col.images[0].shape == (683, 1024, 3) and col.masks[0].shape == (683, 1024)
    assert col.images[1].shape == (240, 320, 3)  # under the limit: as it is
    want = np.asarray(mask.resize((1024, 683), Image.Resampling.BOX)) >= 128
    assert (col.masks[0] ^ want).sum() <= 0.01 * want.sum()
    full = load_collection(tmp_path / "images", tmp_path / "masks", max_side=None)
    assert full.images[0].shape == (2000, 3000, 3)
