"""A folder of images read for the features stage: decoded images, their masks, and what was skipped.

An image that cannot be decoded, whose provided mask is missing or of another size, or whose mask is
refused (empty, near-full) is skipped with its reason; the rest proceeds. Masks come from a folder
(matched by file stem), else from each image's own cut-out (its transparency) or a mask method.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.features.masks import Masker, ProvidedMasks, compute_mask
from miner_core.io.images import list_images, read_image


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


def load_collection(
    folder: Path,
    mask_dir: Path | None = None,
    masker: Masker | None = None,
    progress: Callable[[int, int], None] | None = None,
    cutouts: bool = True,
) -> Collection:
    """Read ``folder`` (see the module docstring); ``mask_dir`` wins over the images' cut-outs (used when
    ``cutouts``), which win over ``masker``. Raises InputError when the folder has no image or none is
    usable."""
    paths = list_images(folder)
    if not paths:
        raise InputError(folder, "no images in this folder")
    if mask_dir is not None:
        masker, cutouts = ProvidedMasks(mask_dir), False
    col = Collection([], [], [] if masker is not None else None)
    for n, p in enumerate(paths):
        try:
            img, cut = read_image(p)
            if masker is not None:
                outcome = compute_mask(masker, img, p.name, cut if cutouts else None)
                if outcome.mask is None:
                    col.skipped.append((p.name, str(outcome.reason)))
                    continue
                assert col.masks is not None
                col.masks.append(outcome.mask)
        except InputError as e:
            col.skipped.append((p.name, e.problem if Path(e.source).name == p.name else str(e)))
            continue
        col.names.append(p.name)
        col.images.append(img)
        if progress is not None:
            progress(n + 1, len(paths))
    if not col.images:
        first = col.skipped[0]
        raise InputError(folder, f"no usable image ({len(col.skipped)} skipped; first: {first[0]}: {first[1]})")
    return col
