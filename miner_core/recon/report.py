"""The cluster report: what :func:`~miner_core.recon.cluster_reconstruction.reconstruct_cluster` writes to
``report.json`` and what the catalogue files (a pydantic model, dumped to JSON only where it leaves the
library: the file, a Prefect task's result).

Units: losses are the mean per-pixel BCE of the rendered silhouette against the mask; ``one_minus_iou``
is 1 - IoU of the mesh's rasterised silhouette and the mask; residuals are pixels of the working frame
(``working_size``); timings are seconds. ``docs/formats.md`` describes the file.
"""

from __future__ import annotations

from typing import Any, Literal

from pydantic import BaseModel, ConfigDict


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid")


class ImageScore(_Model):
    """One image of the cluster: its reprojection loss, 1 - IoU and the share of its mask that the hull of
    the other views leaves unexplained (:mod:`miner_core.recon.agreement`; None under 3 views and in the
    reports written before it)."""

    file: str
    reprojection_loss: float
    one_minus_iou: float
    unexplained: float | None = None


class ClusterScore(_Model):
    """The cluster's scores (means over its images), its mesh, the share of its views that disagree
    with the others (``unexplained`` above :data:`~miner_core.recon.agreement.DISAGREE_AT`) and the mesh's
    asymmetry about its best vertical mirror plane (:mod:`miner_core.recon.symmetry`; None in the reports
    written before it)."""

    reprojection_loss: float
    one_minus_iou: float
    mesh_level: float
    faces: int
    views_disagreeing: float | None = None
    mirror_asymmetry: float | None = None


class LeftOut(_Model):
    """An image left out of the reconstruction, with the reason."""

    file: str
    reason: str


class FittedImage(_Model):
    """A photo whose size differs from the cluster's common frame, and how it was fitted into it
    (:mod:`miner_core.recon.common_frame`): its own ``size`` (w, h) and the ``crop`` (x0, y0, width, height;
    its pixels) resized to the frame. Its camera in ``cameras.json`` is in its own pixel frame."""

    file: str
    size: tuple[int, int]
    crop: tuple[int, int, int, int]


class InitReport(_Model):
    """Where the cameras started: given cameras (``source="cameras"``: only ``recentred_origin``), or
    keypoints from a file, the co-part stage or point tracks (the factorization's and the initialisation's
    figures, and the pose search's report when it ran; point tracks: how many, the verified image pairs and
    the order incremental structure from motion placed the images and, without a camera prior, the focal
    length the tracks fit best, :func:`~miner_core.geometry.focal.choose_focal`: ``{"factor", "focal_px",
    "median_residual_px": {factor: {"direct", "reflected"}}}``)."""

    source: Literal["cameras", "keypoints", "copart", "points"]
    recentred_origin: list[float] | None = None
    segments: int | None = None
    kept_segments: list[int] | None = None
    backbone: str | None = None
    tracks: int | None = None
    verified_pairs: int | None = None
    placed_order: list[str] | None = None
    tracks_choice: dict[str, str] | None = None
    left_out: list[LeftOut] = []
    fallbacks: list[dict[str, Any]] = []
    rejected_entries: int | None = None
    factorization_residual_px: list[float] | None = None
    camera_prior: str | None = None
    reflected: bool | None = None
    perspective_residual_px: list[float] | None = None
    focal: dict[str, Any] | None = None
    pose_search: dict[str, Any] | None = None


class Timings(_Model):
    """Seconds per stage."""

    init: float
    optimise: float
    mesh_and_score: float


class ClusterReport(_Model):
    """The whole report of one cluster."""

    images: list[ImageScore]
    cluster: ClusterScore
    init: InitReport
    timings_s: Timings
    working_size: tuple[int, int]
    image_size: tuple[int, int]
    device: str
    settings: dict[str, Any]
    fitted: list[FittedImage] = []

    @property
    def field_backend(self) -> str:
        """The name of the occupancy field's backend (``settings.backend``)."""
        return str(self.settings["backend"])

    def image(self, file: str) -> ImageScore | None:
        """The score of image ``file`` (a file stem), or None when it was not reconstructed."""
        return next((s for s in self.images if s.file == file), None)

    def to_json(self) -> dict[str, Any]:
        """The JSON form (``report.json``): the fields that were set, so that each kind of start keeps its own
        keys."""
        return self.model_dump(mode="json", exclude_unset=True)
