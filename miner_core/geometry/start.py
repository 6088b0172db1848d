"""The cameras a cluster starts from, under a camera prior (:data:`miner_core.geometry.priors.CAMERA_PRIORS`):
the paper's Eq. 4 from the orthographic factorization (:mod:`miner_core.geometry.init`), or level cameras
(:mod:`miner_core.geometry.upright`)."""

from __future__ import annotations

import numpy as np

from miner_core.geometry.factorization import F64, FactorizationResult
from miner_core.geometry.init import PerspectiveInit, ortho_to_perspective, refine_keypoints
from miner_core.geometry.priors import check_camera_prior
from miner_core.geometry.upright import upright_cameras


def initialise_cameras(
    fact: FactorizationResult,
    W: F64,
    width: int,
    height: int,
    z: float = 5.0,
    refine: bool = False,
    center_from_translation: bool = True,
    prior: str = "none",
) -> PerspectiveInit:
    """Perspective initialisation that settles the depth reversal: both twins are converted (and refined
    when ``refine``); the one with the lower median perspective residual is kept. With ``prior`` =
    ``"upright"`` the cameras are level instead (:func:`miner_core.geometry.upright.upright_cameras`,
    which settles the reversal by its own robust cost)."""
    if check_camera_prior(prior) == "upright":
        return upright_cameras(fact, W, width, height, z=z)
    best: PerspectiveInit | None = None
    for reflected, fx in ((False, fact), (True, fact.mirrored())):
        init = ortho_to_perspective(fx, W, width, height, z=z, center_from_translation=center_from_translation)
        if refine:
            init = refine_keypoints(init, W, fact.inliers)
        init = PerspectiveInit(init.cameras, init.points, init.residuals, reflected, init.refined)
        if best is None or np.median(init.residuals) < np.median(best.residuals):
            best = init
    assert best is not None
    return best
