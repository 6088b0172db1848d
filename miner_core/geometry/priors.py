"""Names of the camera priors of :func:`miner_core.geometry.start.initialise_cameras` (a light module: the
settings validate against it without importing the solvers)."""

from __future__ import annotations

from miner_core.errors import InputError

CAMERA_PRIORS = ("none", "upright")
"""none: the paper's Eq. 4 from the orthographic factorization; upright: level cameras
(:mod:`miner_core.geometry.upright`)."""


def _check_name(name: str, valid: tuple[str, ...], source: str) -> str:
    """``name`` when it is one of ``valid``; else InputError naming ``source`` and the valid ones."""
    if name not in valid:
        raise InputError(source, f"unknown {name!r}; valid: {', '.join(valid)}")
    return name


def check_camera_prior(name: str, source: str = "camera prior") -> str:
    """``name`` when it is one of :data:`CAMERA_PRIORS`; else InputError naming ``source`` and the valid ones."""
    return _check_name(name, CAMERA_PRIORS, source)


KEYPOINT_SOURCES = ("auto", "copart", "points")
"""Where a cluster without cameras or a keypoints file gets its tracks: copart (the paper's co-part
keypoints on the backbone, for clusters of different instances), points (SIFT point tracks and incremental
structure from motion, :mod:`miner_core.features.point_tracks` and :mod:`miner_core.geometry.incremental`, for
photographs of one object), or auto: points when they place enough of the cluster's images
(:func:`miner_core.recon.cluster_reconstruction.points_suffice`), else copart, the choice recorded."""


def check_keypoint_source(name: str, source: str = "keypoint source") -> str:
    """``name`` when it is one of :data:`KEYPOINT_SOURCES`; else InputError naming ``source`` and the valid ones."""
    return _check_name(name, KEYPOINT_SOURCES, source)
