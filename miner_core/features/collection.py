"""A folder of images read for the features stage: decoded images, their masks, and what was skipped.

An image that cannot be decoded, whose provided mask is missing or of another size, or whose mask is
refused (empty, near-full) is skipped with its reason; so is a near duplicate (the same photograph resized,
re-encoded or recoloured: perceptual hashes within :data:`~miner_core.io.phash.NEAR_DUPLICATE_BITS`)
of another image, of which the copy with the most pixels is kept (:func:`near_duplicates`): two copies would
add a view of no baseline, whose point tracks fit any depth. The rest proceeds, each photo and its mask
:func:`shrunk` to at most :data:`FEATURES_MAX_SIDE` pixels on the longer side. Masks come from a folder
(matched by file stem), else from each image's own cut-out (its transparency) or a mask method.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image

from miner_core.errors import InputError
from miner_core.features.masks import Masker, ProvidedMasks, compute_mask
from miner_core.geometry.frame import working_size
from miner_core.io.images import list_images, read_image, resize_image, resize_mask
from miner_core.io.phash import NEAR_DUPLICATE_BITS, perceptual_hash, phash_distance

FEATURES_MAX_SIDE = 1024
"""The longer side, in pixels, that the features stage keeps of a photo (the acquisition stores no more): the
embeddings see 224 px and the point tracks 640, and at full size a folder of 4000 x 3000 photos held 48 MB
each in memory (1.2 GB for 24 of them)."""


@dataclass
class Collection:
    """Images (H_i, W_i, 3) uint8 RGB of a folder, in file-name order (shrunk to at most
    :data:`FEATURES_MAX_SIDE` on the longer side), with masks (H_i, W_i) bool or None.

    Attributes:
        names: file names of the usable images.
        images: their pixels.
        masks: their masks, or None when the collection is unmasked.
        skipped: (file name, reason) of each image left out.
    """

    names: list[str]
    images: list[NDArray[np.uint8]]
    masks: list[NDArray[np.bool_]] | None
    skipped: list[tuple[str, str]] = field(default_factory=list)


def near_duplicates(images: list[tuple[str, str, int]], bits: int) -> dict[str, str]:
    """``{name: kept}`` for each of the ``images`` (name, perceptual hash, pixels of the photo) that is a near
    duplicate (hashes within ``bits``) of the image ``kept``: of each set of copies the one with the most
    pixels is kept, the first by name on a tie."""
    kept: list[tuple[str, str]] = []
    out: dict[str, str] = {}
    for name, h, _ in sorted(images, key=lambda e: (-e[2], e[0])):
        twin = next((k for k, other in kept if phash_distance(other, h) <= bits), None)
        if twin is None:
            kept.append((name, h))
        else:
            out[name] = twin
    return out


def shrunk(
    img: NDArray[np.uint8], mask: NDArray[np.bool_] | None, max_side: int | None
) -> tuple[NDArray[np.uint8], NDArray[np.bool_] | None]:
    """The image (by area averaging) and its mask (by its area fraction at 0.5) at most ``max_side`` pixels
    on the longer side (:func:`~miner_core.geometry.frame.working_size`); as they are when smaller."""
    h, w = img.shape[:2]
    size = working_size(w, h, max_side)
    if size == (w, h):
        return img, mask
    return resize_image(img, size), None if mask is None else resize_mask(mask, size)


def load_collection(
    folder: Path,
    mask_dir: Path | None = None,
    masker: Masker | None = None,
    progress: Callable[[int, int], None] | None = None,
    cutouts: bool = True,
    near_duplicate_bits: int | None = NEAR_DUPLICATE_BITS,
    max_side: int | None = FEATURES_MAX_SIDE,
) -> Collection:
    """Read ``folder`` (see the module docstring); ``mask_dir`` wins over the images' cut-outs (used when
    ``cutouts``), which win over ``masker``; ``near_duplicate_bits`` None keeps near duplicates and
    ``max_side`` None the photos' full size. Raises InputError when the folder has no image or none is
    usable."""
    paths = list_images(folder)
    if not paths:
        raise InputError(folder, "no images in this folder")
    if mask_dir is not None:
        masker, cutouts = ProvidedMasks(mask_dir), False
    col = Collection([], [], [] if masker is not None else None)
    read: list[tuple[str, NDArray[np.uint8], NDArray[np.bool_] | None, int]] = []  # name, pixels, mask, photo size
    for n, p in enumerate(paths):
        try:
            img, cut = read_image(p)
            mask = None
            if masker is not None:
                outcome = compute_mask(masker, img, p.name, cut if cutouts else None)
                if outcome.mask is None:
                    col.skipped.append((p.name, str(outcome.reason)))
                    continue
                mask = outcome.mask
        except InputError as e:
            col.skipped.append((p.name, e.problem if Path(e.source).name == p.name else str(e)))
            continue
        read.append((p.name, *shrunk(img, mask, max_side), img.shape[0] * img.shape[1]))
        if progress is not None:
            progress(n + 1, len(paths))
    dups = {} if near_duplicate_bits is None else near_duplicates(
        [(name, perceptual_hash(Image.fromarray(img)), size) for name, img, _, size in read], near_duplicate_bits
    )  # fmt: skip
    for name, img, mask, _ in read:
        if name in dups:
            col.skipped.append((name, f"a near duplicate of {dups[name]} (perceptual hashes within "
                                      f"{near_duplicate_bits} bits)"))  # fmt: skip
            continue
        col.names.append(name)
        col.images.append(img)
        if col.masks is not None:
            assert mask is not None
            col.masks.append(mask)
    if not col.images:
        first = col.skipped[0]
        raise InputError(folder, f"no usable image ({len(col.skipped)} skipped; first: {first[0]}: {first[1]})")
    return col
