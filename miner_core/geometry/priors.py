"""Names of the camera priors of :func:`miner_core.geometry.start.initialise_cameras` (a light module: the
settings validate against it without importing the solvers)."""

from __future__ import annotations

from miner_core.errors import InputError

CAMERA_PRIORS = ("none", "upright")
"""none: the paper's Eq. 4 from the orthographic factorization; upright: level cameras
(:mod:`miner_core.geometry.upright`)."""


def check_camera_prior(name: str, source: str = "camera prior") -> str:
    """``name`` when it is one of :data:`CAMERA_PRIORS`; else InputError naming ``source`` and the valid ones."""
    if name not in CAMERA_PRIORS:
        raise InputError(source, f"unknown {name!r}; valid: {', '.join(CAMERA_PRIORS)}")
    return name
