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
