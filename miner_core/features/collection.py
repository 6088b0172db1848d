"""A folder of images read for the features stage: decoded images, their masks, and what was skipped.

An image that cannot be decoded, whose provided mask is missing or of another size, or whose mask is
refused (empty, near-full) is skipped with its reason; so is a near duplicate (the same photograph resized,
re-encoded or recoloured: perceptual hashes within :data:`~miner_core.io.phash.NEAR_DUPLICATE_BITS`)
of another image, of which the copy with the most pixels is kept (:func:`near_duplicates`): two copies would
add a view of no baseline, whose point tracks fit any depth. The rest proceeds. Masks come from a folder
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
from miner_core.io.images import list_images, read_image
from miner_core.io.phash import NEAR_DUPLICATE_BITS, perceptual_hash, phash_distance


@dataclass
class Collection:
    """Images (H_i, W_i, 3) uint8 RGB of a folder, in file-name order, with masks (H_i, W_i) bool or None.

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


def _reason(e: InputError, p: Path) -> str:
    """Why ``p`` is skipped: the problem, naming the input only when it is another file (its mask)."""
    return e.problem if Path(e.source).name == p.name else str(e)


def near_duplicates(images: list[tuple[str, NDArray[np.uint8]]], bits: int) -> dict[str, str]:
    """``{name: kept}`` for each of the named (H, W, 3) ``images`` that is a near duplicate (perceptual hashes
    within ``bits``) of the image ``kept``: of each set of copies the one with the most pixels is kept, the
    first by name on a tie."""
    hashes = {name: perceptual_hash(Image.fromarray(img)) for name, img in images}
    kept: list[str] = []
    out: dict[str, str] = {}
    for name, _ in sorted(images, key=lambda e: (-e[1].shape[0] * e[1].shape[1], e[0])):
        twin = next((k for k in kept if phash_distance(hashes[k], hashes[name]) <= bits), None)
        if twin is None:
            kept.append(name)
        else:
            out[name] = twin
    return out


def load_collection(
    folder: Path,
    mask_dir: Path | None = None,
    masker: Masker | None = None,
    progress: Callable[[int, int], None] | None = None,
    cutouts: bool = True,
    near_duplicate_bits: int | None = NEAR_DUPLICATE_BITS,
) -> Collection:
    """Read ``folder`` (see the module docstring); ``mask_dir`` wins over the images' cut-outs (used when
    ``cutouts``), which win over ``masker``; ``near_duplicate_bits`` None keeps near duplicates. Raises
    InputError when the folder has no image or none is usable."""
    paths = list_images(folder)
    if not paths:
        raise InputError(folder, "no images in this folder")
    if mask_dir is not None:
        masker, cutouts = ProvidedMasks(mask_dir), False
    col = Collection([], [], [] if masker is not None else None)
    decoded: list[tuple[int, Path, NDArray[np.uint8], NDArray[np.bool_] | None]] = []
    for n, p in enumerate(paths):
        try:
            decoded.append((n, p, *read_image(p)))
        except InputError as e:
            col.skipped.append((p.name, _reason(e, p)))
    dups = {} if near_duplicate_bits is None else near_duplicates([(p.name, im) for _, p, im, _ in decoded],
                                                                  near_duplicate_bits)  # fmt: skip
    for n, p, img, cut in decoded:
        if p.name in dups:
            col.skipped.append((p.name, f"a near duplicate of {dups[p.name]} (perceptual hashes within "
                                        f"{near_duplicate_bits} bits)"))  # fmt: skip
            continue
        if masker is not None:
            try:
                outcome = compute_mask(masker, img, p.name, cut if cutouts else None)
            except InputError as e:
                col.skipped.append((p.name, _reason(e, p)))
                continue
            if outcome.mask is None:
                col.skipped.append((p.name, str(outcome.reason)))
                continue
            assert col.masks is not None
            col.masks.append(outcome.mask)
        col.names.append(p.name)
        col.images.append(img)
        if progress is not None:
            progress(n + 1, len(paths))
    if not col.images:
        first = col.skipped[0]
        raise InputError(folder, f"no usable image ({len(col.skipped)} skipped; first: {first[0]}: {first[1]})")
    return col
