"""A folder read for the features stage (`miner_core.features.collection`): near duplicates of a photograph
(the same photo resized, re-encoded, recoloured) are skipped with the kept photo's name, while distinct views
of one object, even neighbouring ones, are all kept (middlebury-dino photographs)."""

from __future__ import annotations

import shutil
from pathlib import Path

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
    assert col.images[2].shape == (960, 1280, 3)
    assert [n for n, _ in col.skipped] == ["dino0002.png", "y_cmyk.jpg"]
    reason = "a near duplicate of z_large.jpg (perceptual hashes within 4 bits)"
    assert [r for _, r in col.skipped] == [reason, reason]


def test_duplicates_kept_when_asked(folder: Path) -> None:
    col = load_collection(folder, near_duplicate_bits=None)
    assert sorted(col.names) == sorted([*(f"{v}.png" for v in VIEWS), "y_cmyk.jpg", "z_large.jpg"]) and not col.skipped
