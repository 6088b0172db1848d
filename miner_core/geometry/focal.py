"""The focal length of cameras from a scaled-orthographic reconstruction, chosen by the keypoints.

Beyond the paper. Paper Eq. 4 gives every camera the focal length of the image size. For the co-part
keypoints that is the paper's choice; but point tracks (:mod:`miner_core.geometry.incremental`) are fitted
to well under a pixel by a scaled-orthographic model, and a photograph taken with a long lens from afar is
nearly orthographic. Converted at the image size's focal, such a reconstruction gets cameras whose
perspective is several times too strong: on middlebury-dino (true focal about 5 x the image size) the
tracks' cameras sit 5 px (median) from their own tracks, and the shape carved from them scores F1 0.840
against the hull; at a longer focal the residual is 0.3 px.

:func:`choose_focal` converts the factorization (both depth-reversal twins) at each focal of
``factors`` x the image size (:func:`~miner_core.geometry.init.ortho_to_perspective`), runs the perspective
keypoint adjustment at that focal (:func:`~miner_core.geometry.init.refine_keypoints`), and keeps the
focal and twin whose adjusted cameras fit the keypoints best (lowest median residual). No ground truth
enters: the tracks themselves say how much perspective the images show. On exact tracks of perspective
cameras with noise of 0.3 px (``tests/geometry/test_focal.py``) it picks the true focal within a factor
of 2, for true focals of 1 to 16 x the image size, and the right twin; the adjusted residual is what
tells them apart (the converted one, before adjustment, always prefers the longest focal).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from miner_core.geometry.factorization import F64, FactorizationResult
from miner_core.geometry.init import PerspectiveInit, ortho_to_perspective, refine_keypoints

FOCAL_FACTORS: tuple[float, ...] = (1.0, 2.0, 4.0, 8.0, 16.0)
"""Focal lengths tried, in multiples of the image size (``max(width, height)``): the paper's, up to
nearly orthographic."""


@dataclass(frozen=True)
class FocalChoice:
    """Result of :func:`choose_focal`.

    Attributes:
        init: the kept cameras and points (adjusted at the kept focal; ``reflected`` says which twin).
        factor: the kept focal in multiples of the image size; ``focal_px`` in pixels.
        median_residual_px: each tried focal's adjusted median residual (pixels), per twin:
            ``{factor: {"direct": ..., "reflected": ...}}``.
    """

    init: PerspectiveInit
    factor: float
    focal_px: float
    median_residual_px: dict[float, dict[str, float]]


def choose_focal(
    fact: FactorizationResult,
    W: F64,
    width: int,
    height: int,
    z: float = 5.0,
    factors: tuple[float, ...] = FOCAL_FACTORS,
) -> FocalChoice:
    """Cameras at the focal length and twin whose perspective adjustment fits the keypoints best (module
    docstring).

    Args:
        fact: the scaled-orthographic factorization (motion in pixels per unit of its structure).
        W: (2F, P) the measurements it was computed from, pixels; ``fact.inliers`` are the entries used.
        width, height: image size in pixels (every image of the cluster shares it).
        z: the depth of the mean camera (:func:`~miner_core.geometry.init.ortho_to_perspective`).
        factors: focal lengths to try, multiples of ``max(width, height)``.
    """
    if not factors:
        raise ValueError("choose_focal needs at least one focal factor")
    size = float(max(width, height))
    best: tuple[float, float, PerspectiveInit] | None = None
    table: dict[float, dict[str, float]] = {}
    for factor in factors:
        table[factor] = {}
        for reflected, fx in ((False, fact), (True, fact.mirrored())):
            init = ortho_to_perspective(fx, W, width, height, z=z, focal=factor * size)
            init = refine_keypoints(PerspectiveInit(init.cameras, init.points, init.residuals, reflected), W,
                                    fact.inliers)  # fmt: skip
            med = float(np.median(init.residuals))
            table[factor]["reflected" if reflected else "direct"] = med
            if best is None or med < best[0]:
                best = (med, factor, init)
    assert best is not None
    return FocalChoice(init=best[2], factor=best[1], focal_px=best[1] * size, median_residual_px=table)
