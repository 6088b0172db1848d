"""One cluster end to end, as ``shapeminer reconstruct`` runs it: images and masks from folders, initial
cameras from a cameras file or from keypoints (rigid factorization + Eq. 4), bundle-adjusting occupancy
reconstruction, meshing, reprojection error, and the outputs ``mesh.ply``, ``mesh.glb``, ``cameras.json``
and ``report.json``.

File formats (cameras in the OpenCV convention, world-to-camera, each image's pixel frame):

* cameras: ``{"images": [{"file", "R": 3x3, "t": 3, "K": 3x3}]}``
* keypoints: ``{"images": [{"file", "points": [[u, v] or null, ...]}]}`` (the same point order in every image)
* report: :class:`~miner_core.recon.report.ClusterReport`

The images of the cluster are those the file lists; masks match images by file stem. With neither file,
every image of the folder is in the cluster and the keypoints come from the co-part stage
(:mod:`miner_core.features.copart`) on the configured backbone (the weights-free stand-in when its
weights are missing, recorded in the report); images with fewer than 3 keypoints are left out (listed in
the report with the reason) and points seen in fewer than 2 images are dropped.

The stages, each with a named result: :func:`read_cluster` (:class:`ClusterInputs`), :func:`working_frame`
(:class:`WorkingFrame`), :func:`start_from_cameras` or :func:`start_from_keypoints` (:class:`CameraStart`),
:func:`optimise` (:class:`Optimised`), :func:`mesh_and_score` (:class:`ScoredShape`) and
:func:`write_outputs` (:class:`ClusterOutputs`).
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import trimesh
from numpy.typing import NDArray

from miner_core.errors import InputError
from miner_core.features.backbones import Fallback
from miner_core.geometry.cameras import Camera
from miner_core.geometry.factorization import FactorizationResult, measurement_matrix, rigid_factorization
from miner_core.geometry.focal import choose_focal
from miner_core.geometry.frame import (
    pixel_scale_matrix,
    rescale_camera,
    shift_cameras,
    silhouette_centre,
    working_size,
)
from miner_core.geometry.init import PerspectiveInit
from miner_core.geometry.priors import check_camera_prior, check_keypoint_source
from miner_core.geometry.start import initialise_cameras
from miner_core.geometry.upright import cheapest_twin, upright_twins
from miner_core.io.images import IMAGE_EXTENSIONS, image_size, list_images, read_image, read_mask, resize_mask
from miner_core.io.meshes import save_mesh
from miner_core.recon.agreement import ViewAgreement, view_agreement
from miner_core.recon.common_frame import (
    COMMON_MAX_SIDE,
    Fit,
    camera_to_common,
    camera_to_photo,
    common_size,
    fit_image,
    fit_pixels,
    points_to_common,
)
from miner_core.recon.mesh import FieldMesh, extract_mesh
from miner_core.recon.optimize import ReconConfig, ReconResult, reconstruct
from miner_core.recon.pose_search import pose_search_report, search_poses
from miner_core.recon.report import (
    ClusterReport,
    ClusterScore,
    FittedImage,
    ImageScore,
    InitReport,
    LeftOut,
    Timings,
)
from miner_core.recon.score import ReprojectionError, reprojection_error
from miner_core.recon.symmetry import MirrorSymmetry, cameras_up, mirror_asymmetry

log = logging.getLogger(__name__)

Progress = Callable[[int, int, float], None]


@dataclass
class ClusterOutputs:
    """Paths written by :func:`reconstruct_cluster` and the report it wrote."""

    mesh_ply: Path
    mesh_glb: Path
    cameras_json: Path
    report_json: Path
    report: ClusterReport


@dataclass
class ClusterInputs:
    """The cluster as read: image names (file stems), masks (H, W) at the images' common size ``width`` x
    ``height`` (pixels; photos of other sizes fitted into it, :mod:`miner_core.recon.common_frame`), and
    what the cameras start from. Cameras and keypoints are in that common frame.

    Attributes:
        source: ``cameras`` (a cameras file), ``keypoints`` (a keypoints file), ``copart`` (the co-part
            stage on the backbone) or ``points`` (point tracks, already registered by incremental structure
            from motion).
        src: the file (or, for co-part keypoints, the folder) that errors name.
        cameras: the given cameras (OpenCV, world-to-camera, each image's pixel frame), for ``cameras``.
        keypoints: (N, P, 2) keypoints in each image's pixel frame, NaN where missing, for the others.
        left_out: images of the folder left out (co-part keypoints: fewer than 3; point tracks: too few
            reconstructed points to place the view).
        copart: what the co-part or the point-track stage reports (for ``copart``: segments, kept segments,
            backbone; for ``points``: tracks, verified pairs, the order the views were placed).
        registered: for ``points``, the incremental factorization of the kept images (the common frame).
        fits: per image, how its photo was fitted into the common frame (None: it has the frame's size);
            empty for inputs built by hand: every photo has it.
    """

    source: Literal["cameras", "keypoints", "copart", "points"]
    src: Path
    stems: list[str]
    masks: list[NDArray[np.bool_]]
    width: int
    height: int
    cameras: list[Camera] | None = None
    keypoints: NDArray[np.float64] | None = None
    left_out: list[LeftOut] = field(default_factory=list)
    copart: dict[str, Any] = field(default_factory=dict)
    registered: FactorizationResult | None = None
    fits: list[Fit | None] = field(default_factory=list)


@dataclass
class WorkingFrame:
    """The pixel frame the reconstruction works in: the images' ``full_width`` x ``full_height`` scaled to
    ``width`` x ``height`` by ``to_work`` (3, 3) (:func:`~miner_core.geometry.frame.pixel_scale_matrix`), and
    the masks resized to it; ``fits`` as :class:`ClusterInputs`' (the photos' own frames, for the output)."""

    width: int
    height: int
    full_width: int
    full_height: int
    to_work: NDArray[np.float64]
    masks: list[NDArray[np.bool_]]
    fits: list[Fit | None] = field(default_factory=list)


@dataclass
class CameraStart:
    """The cameras the bundle adjustment starts from (working frame) and what the report says of them.

    Attributes:
        centre: (3,) the world point moved to the origin (given cameras; undone on output), else None.
        twins: for the pose search, both depth-reversal twins' level cameras, else None.
        keypoint_twin: the twin the keypoints alone prefer (the pose search's starting guess).
        fact: the rigid factorization (keypoint starts); W its (2N, P) measurement matrix.
    """

    cameras: list[Camera]
    init: InitReport
    centre: NDArray[np.float64] | None = None
    twins: list[PerspectiveInit] | None = None
    keypoint_twin: PerspectiveInit | None = None
    fact: FactorizationResult | None = None
    W: NDArray[np.float64] | None = None


@dataclass
class Optimised:
    """The bundle adjustment's result and, after a pose search, each image's loss under the chosen poses."""

    result: ReconResult
    image_losses: NDArray[np.float64] | None


@dataclass
class ScoredShape:
    """The mesh and the cameras in the output frame (the given cameras' world, each image's pixel frame),
    with the mesh extraction and the reprojection error in the working frame."""

    mesh: trimesh.Trimesh
    cameras: list[Camera]
    field_mesh: FieldMesh
    error: ReprojectionError
    agreement: ViewAgreement | None = None
    symmetry: MirrorSymmetry | None = None


def _read_json(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise InputError(path, "missing")
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise InputError(path, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) or not data["images"]:
        raise InputError(path, 'expected {"images": [...]} with at least one image')
    return data


def _find(folder: Path, stem: str, exts: tuple[str, ...], what: str) -> Path:
    for ext in exts:
        p = folder / f"{stem}{ext}"
        if p.is_file():
            return p
    raise InputError(folder / stem, f"no {what} with this name in {folder}")


def _matrix(entry: dict[str, Any], key: str, shape: tuple[int, ...], src: Path) -> NDArray[np.float64]:
    try:
        arr = np.asarray(entry[key], dtype=np.float64)
    except (KeyError, TypeError, ValueError):
        raise InputError(src, f"{entry.get('file')}: missing or malformed {key!r}") from None
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise InputError(src, f"{entry.get('file')}: {key!r} must be a finite {shape} array")
    return arr


def load_cluster(
    folder: Path, masks_dir: Path, listing: dict[str, Any], src: Path, max_side: int | None = COMMON_MAX_SIDE
) -> Loaded:
    """Names (file stems), masks (H, W), the common frame's size (at most ``max_side`` on its longer side) and
    each photo's fit into it (:mod:`miner_core.recon.common_frame`) of the images a file lists. Without a mask
    folder each image's own cut-out (its transparency, :func:`~miner_core.io.images.cutout_mask`) is its mask,
    and an image without one is an error naming it."""
    if not folder.is_dir():
        raise InputError(folder, "not a folder")
    cutouts = not masks_dir.is_dir()
    stems, masks, sizes = [], [], []
    for entry in listing["images"]:
        if not isinstance(entry, dict) or "file" not in entry:
            raise InputError(src, 'every image entry needs a "file"')
        stem = Path(str(entry["file"])).stem
        img_path = _find(folder, stem, IMAGE_EXTENSIONS, "image")
        wh = image_size(img_path)
        if cutouts:
            cut = read_image(img_path)[1]
            if cut is None:
                raise InputError(img_path, f"no mask: {masks_dir} is not a folder (pass --masks) and the image has "
                                 "no transparency to cut the object out by")  # fmt: skip
            m = cut
        else:
            m = read_mask(_find(masks_dir, stem, (".png",), "mask"))
        if m.shape != (wh[1], wh[0]):
            raise InputError(
                masks_dir / f"{stem}.png", f"mask is {m.shape[1]}x{m.shape[0]} but its image is {wh[0]}x{wh[1]}"
            )
        stems.append(stem)
        masks.append(m)
        sizes.append(wh)
    frame = common_size(sizes, max_side)
    fits = [None if wh == frame else fit_image(wh, m, frame) for wh, m in zip(sizes, masks, strict=True)]
    masks = [m if f is None else fit_pixels(m, f, frame, mask=True) for m, f in zip(masks, fits, strict=True)]
    return stems, masks, frame[0], frame[1], fits


def read_fitted_rgb(
    folder: Path, stems: list[str], fits: list[Fit | None], frame: tuple[int, int]
) -> list[NDArray[np.uint8]]:
    """The (H, W, 3) uint8 RGB images of ``stems`` in ``folder``, each fitted into the common ``frame`` (W, H)
    as ``fits`` say."""
    from miner_core.io.images import read_rgb

    imgs = [read_rgb(_find(folder, st, IMAGE_EXTENSIONS, "image")) for st in stems]
    return [im if f is None else fit_pixels(im, f, frame) for im, f in zip(imgs, fits, strict=True)]


def copart_keypoints(
    folder: Path, stems: list[str], masks: list[NDArray[np.bool_]], backbone: Any, fits: list[Fit | None] | None = None
) -> tuple[NDArray[np.float64], dict[str, Any]]:
    """(N, P, 2) keypoints of the cluster's images from the co-part stage (the common frame of ``masks``, into
    which ``fits`` fit the photos of other sizes; a point with any non-finite coordinate is NaN in both) and
    what to report of the stage."""
    from miner_core.features.copart import keypoints_from_backbone

    h, w = masks[0].shape
    imgs = read_fitted_rgb(folder, stems, fits or [None] * len(stems), (w, h))
    kp = keypoints_from_backbone(imgs, backbone, masks)
    pts = np.array(kp.points, dtype=np.float64)
    pts[~np.isfinite(pts).all(-1)] = np.nan
    info = {"segments": kp.copart.n_segments, "kept_segments": kp.copart.kept.tolist(), "backbone": backbone.name}
    return pts, info


def parse_keypoints(listing: dict[str, Any], src: Path) -> NDArray[np.float64]:
    """(N, P, 2) keypoints of a keypoints listing (NaN for null), validated; errors name ``src``."""
    rows = []
    for e in listing["images"]:
        pts = e.get("points")
        if not isinstance(pts, list):
            raise InputError(src, f"{e['file']}: missing 'points'")
        row = [[np.nan, np.nan] if p is None else p for p in pts]
        try:
            arr_row = np.asarray(row, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(src, f"{e['file']}: points must be [u, v] pairs or null") from None
        given = np.array([p is not None for p in pts], dtype=bool)
        if arr_row.ndim != 2 or arr_row.shape[1:] != (2,):
            raise InputError(src, f"{e['file']}: points must be [u, v] pairs or null")
        if not np.all(np.isfinite(arr_row[given])):
            raise InputError(src, f"{e['file']}: NaN or infinite keypoint (use null for a missing point)")
        rows.append(row)
    if len({len(r) for r in rows}) != 1:
        raise InputError(src, "every image must list the same number of points")
    arr = np.asarray(rows, dtype=np.float64)
    if arr.ndim != 3 or arr.shape[2] != 2:
        raise InputError(src, "points must be [u, v] pairs or null")
    return arr


def parse_cameras(listing: dict[str, Any], src: Path, width: int, height: int) -> list[Camera]:
    """The cameras of a cameras listing (each image's pixel frame, ``width`` x ``height``), validated."""
    return [
        Camera(
            R=_matrix(e, "R", (3, 3), src),
            t=_matrix(e, "t", (3,), src),
            K=_matrix(e, "K", (3, 3), src),
            width=width,
            height=height,
        )
        for e in listing["images"]
    ]


Loaded = tuple[list[str], list[NDArray[np.bool_]], int, int, list[Fit | None]]
"""Image names (file stems), masks, the common frame's width and height and each photo's fit into it
(:func:`load_cluster`)."""


def _folder_images(folder: Path, masks_dir: Path, max_side: int | None) -> Loaded:
    """Every image of ``folder`` with its mask (:func:`load_cluster`); InputError when there is none."""
    listing = {"images": [{"file": p.name} for p in list_images(folder)]}
    if not listing["images"]:
        raise InputError(folder, "no images in this folder")
    return load_cluster(folder, masks_dir, listing, folder, max_side)


def _copart_inputs(folder: Path, loaded: Loaded, backbone: Any) -> ClusterInputs:
    """The ``loaded`` images of ``folder``, keypoints from the co-part stage; images with fewer than 3
    keypoints among the points seen twice or more are left out, and those points are the cluster's."""
    if backbone is None:
        raise InputError("--backbone", "co-part keypoints need a backbone")
    stems, masks, width, height, fits = loaded
    pts, info = copart_keypoints(folder, stems, masks, backbone, fits)
    seen = np.asarray(np.isfinite(pts).all(2), dtype=bool)
    good_pts = np.asarray(seen.sum(0) >= 2, dtype=bool)
    keep = [i for i in range(len(stems)) if seen[i, good_pts].sum() >= 3]
    left_out = [
        LeftOut(file=stems[i], reason=f"{int(seen[i, good_pts].sum())} co-part keypoints (need 3)")
        for i in sorted(set(range(len(stems))) - set(keep))
    ]
    if len(keep) < 3:
        raise InputError(folder, f"only {len(keep)} images have 3 or more co-part keypoints; need 3")
    return ClusterInputs(
        "copart", folder, [stems[i] for i in keep], [masks[i] for i in keep], width, height,
        keypoints=pts[keep][:, good_pts], left_out=left_out, copart=info, fits=[fits[i] for i in keep],
    )  # fmt: skip


POINT_TRACK_MIN_SUPPORT = 16
"""Reconstructed point tracks a view must see to be placed
(:func:`~miner_core.geometry.incremental.incremental_factorization`)."""


def _points_inputs(folder: Path, loaded: Loaded) -> ClusterInputs:
    """The ``loaded`` images of ``folder``, point tracks between them
    (:func:`~miner_core.features.point_tracks.point_tracks`) registered by
    :func:`~miner_core.geometry.incremental.incremental_factorization`; the images it cannot place are left
    out with their support, and the tracks it reconstructs are the cluster's."""
    from miner_core.features.point_tracks import point_tracks
    from miner_core.geometry.incremental import incremental_factorization

    stems, masks, width, height, fits = loaded
    if len(stems) < 3:
        raise InputError(folder, f"{len(stems)} images; point tracks need 3 or more")
    imgs = read_fitted_rgb(folder, stems, fits, (width, height))
    tracks = point_tracks(imgs, masks)
    need = POINT_TRACK_MIN_SUPPORT
    try:
        inc = incremental_factorization(tracks.points, min_support=need)
    except InputError as e:
        raise InputError(folder, f"point tracks: {e.problem}") from None
    placed = set(inc.views.tolist())
    left_out = [
        LeftOut(file=stems[i], reason=f"sees {int(inc.support[i])} reconstructed point tracks (need {need})")
        for i in range(len(stems)) if i not in placed
    ]  # fmt: skip
    info = {"tracks": int(tracks.points.shape[1]), "verified_pairs": len(tracks.pairs),
            "placed_order": [stems[i] for i in inc.order]}  # fmt: skip
    views = inc.views.tolist()
    return ClusterInputs(
        "points", folder, [stems[i] for i in views], [masks[i] for i in views], width, height,
        keypoints=tracks.points[np.ix_(inc.views, inc.points)], left_out=left_out, copart=info,
        registered=inc.factorization, fits=[fits[i] for i in views],
    )  # fmt: skip


def points_suffice(inputs: ClusterInputs, images: int) -> str | None:
    """None when point tracks placed enough of a cluster's ``images`` for ``keypoint_source="auto"`` to use
    them: at least 6 and a third of them (the dino: 11 of 24); else the reason they did not."""
    need = max(6, -(-images // 3))
    if len(inputs.stems) >= need:
        return None
    return f"point tracks placed {len(inputs.stems)} of {images} images (need {need})"


def _auto_inputs(folder: Path, loaded: Loaded, backbone: Any) -> ClusterInputs:
    """Point tracks when they suffice (:func:`points_suffice`), else the co-part keypoints; the choice and
    its reason go into the inputs' report (``tracks_choice``)."""
    try:
        pts = _points_inputs(folder, loaded)
        why = points_suffice(pts, len(pts.stems) + len(pts.left_out))
    except InputError as e:
        why = e.problem
    if why is None:
        pts.copart["tracks_choice"] = {"requested": "auto", "used": "points"}
        return pts
    cp = _copart_inputs(folder, loaded, backbone)
    cp.copart["tracks_choice"] = {"requested": "auto", "used": "copart", "reason": why}
    return cp


def read_cluster(
    folder: Path,
    masks_dir: Path,
    cameras_file: Path | None = None,
    keypoints_file: Path | None = None,
    backbone: Any = None,
    keypoint_source: str = "copart",
    frame_max_side: int | None = COMMON_MAX_SIDE,
) -> ClusterInputs:
    """The cluster's images, masks and camera source (the module docstring): the images a cameras or
    keypoints file lists, else every image of ``folder`` with co-part keypoints from ``backbone`` or,
    with ``keypoint_source="points"``, point tracks (:data:`~miner_core.geometry.priors.KEYPOINT_SOURCES`);
    in a common frame at most ``frame_max_side`` on its longer side (None: the photos' size)."""
    if cameras_file is not None and keypoints_file is not None:
        raise InputError("--cameras/--keypoints", "give at most one of them")
    check_keypoint_source(keypoint_source, "--tracks")
    src = cameras_file or keypoints_file
    if src is None:
        loaded = _folder_images(folder, masks_dir, frame_max_side)
        if keypoint_source == "points":
            return _points_inputs(folder, loaded)
        if keypoint_source == "auto":
            return _auto_inputs(folder, loaded, backbone)
        return _copart_inputs(folder, loaded, backbone)
    listing = _read_json(src)
    stems, masks, width, height, fits = load_cluster(folder, masks_dir, listing, src, frame_max_side)
    if cameras_file is not None:  # given in each photo's own pixel frame
        cams = [c if f is None else camera_to_common(c, f, (width, height))
                for c, f in zip(parse_cameras(listing, src, width, height), fits, strict=True)]  # fmt: skip
        return ClusterInputs("cameras", src, stems, masks, width, height, cameras=cams, fits=fits)
    kps = parse_keypoints(listing, src)
    kps = np.stack([k if f is None else points_to_common(k, f) for k, f in zip(kps, fits, strict=True)])
    return ClusterInputs("keypoints", src, stems, masks, width, height, keypoints=kps, fits=fits)


def working_frame(inputs: ClusterInputs, max_side: int | None) -> WorkingFrame:
    """The resize policy: the longer side at most ``max_side`` pixels (None: as they are), masks resized
    with area averaging and thresholded at 0.5."""
    width, height = working_size(inputs.width, inputs.height, max_side)
    masks = inputs.masks
    if (width, height) != (inputs.width, inputs.height):
        masks = [resize_mask(m, (width, height)) for m in masks]
    to_work = pixel_scale_matrix(width / inputs.width, height / inputs.height)
    return WorkingFrame(width, height, inputs.width, inputs.height, to_work, masks, inputs.fits)


def start_from_cameras(cameras: list[Camera], frame: WorkingFrame) -> CameraStart:
    """The given cameras in the working frame, with the world origin moved to where they look at the object:
    the field is a cube around the origin, and a calibration rig's origin may lie at the object's foot or
    beside it (undone on output)."""
    cams = [Camera(R=c.R, t=c.t, K=frame.to_work @ c.K, width=frame.width, height=frame.height) for c in cameras]
    centre = silhouette_centre(frame.masks, cams)
    init = InitReport(source="cameras", recentred_origin=centre.tolist())
    return CameraStart(shift_cameras(cams, centre), init, centre=centre)


def start_from_keypoints(
    inputs: ClusterInputs,
    frame: WorkingFrame,
    cfg: ReconConfig,
    z: float,
    camera_prior: str,
    pose_search: bool,
    fallbacks: list[dict[str, Any]],
) -> CameraStart:
    """Cameras from the keypoints: rigid factorization, then the prior's initialisation (Eq. 4, or level
    cameras); with the pose search, both level twins go on to it. Point tracks without a camera prior get
    the focal length and twin they fit best (:func:`~miner_core.geometry.focal.choose_focal`)."""
    assert inputs.keypoints is not None
    arr = inputs.keypoints * frame.to_work[[0, 1], [0, 1]] + frame.to_work[:2, 2]  # into the working frame
    W, vis = measurement_matrix(arr)
    if inputs.registered is not None:  # point tracks: registered already, in the images' own pixels
        fact = inputs.registered.mapped(frame.to_work)
    else:
        fact = rigid_factorization(W, vis, names=inputs.stems, seed=cfg.seed)
    twins, focal = None, None
    if pose_search and camera_prior == "upright":
        pairs = upright_twins(fact, W, frame.width, frame.height, z=z)
        twins = [tw for _, tw in pairs]
        init = cheapest_twin(pairs)  # what initialise_cameras(prior="upright") gives
    elif inputs.registered is not None and camera_prior == "none":  # point tracks: the focal they fit best
        choice = choose_focal(fact, W, frame.width, frame.height, z=z)
        init = choice.init
        focal = {"factor": choice.factor, "focal_px": choice.focal_px,
                 "median_residual_px": {str(k): v for k, v in choice.median_residual_px.items()}}  # fmt: skip
    else:
        init = initialise_cameras(fact, W, frame.width, frame.height, z=z, prior=camera_prior)
    report = InitReport(
        source=inputs.source if inputs.source in ("copart", "points") else "keypoints",
        **inputs.copart,
        left_out=inputs.left_out,
        fallbacks=fallbacks,
        rejected_entries=int(fact.rejected.sum()),
        factorization_residual_px=fact.residuals.tolist(),
        camera_prior=camera_prior,
        reflected=init.reflected,
        perspective_residual_px=init.residuals.tolist(),
        **({"focal": focal} if focal is not None else {}),
    )
    if pose_search and twins is None:
        report.pose_search = {"skipped": f"needs the upright camera prior (got {camera_prior!r})"}
    return CameraStart(init.cameras, report, twins=twins, keypoint_twin=init, fact=fact, W=W)


def optimise(
    start: CameraStart, frame: WorkingFrame, cfg: ReconConfig, stems: list[str], progress: Progress | None
) -> Optimised:
    """Bundle adjustment from the start's cameras, or the pose search over both twins when it has them
    (the report then records the search and the twin it kept)."""
    if start.twins is None:
        return Optimised(reconstruct(frame.masks, start.cameras, cfg, names=stems, progress=progress), None)
    assert start.fact is not None and start.W is not None and start.keypoint_twin is not None
    found = search_poses(frame.masks, start.twins, start.W, start.fact.inliers, cfg, names=stems, progress=progress)
    start.init.pose_search = {
        **pose_search_report(found, stems),
        "twin_by_keypoint_cost": "reversed" if start.keypoint_twin.reflected else "direct",
    }
    start.init.reflected = found.init.reflected  # the twin the reconstruction started from
    start.init.perspective_residual_px = found.init.residuals.tolist()
    return Optimised(found.best.result, found.best.image_losses)


def mesh_and_score(opt: Optimised, frame: WorkingFrame, centre: NDArray[np.float64] | None) -> ScoredShape:
    """The field's mesh, its reprojection error, the views' agreement under the final cameras (from 3
    views; :mod:`miner_core.recon.agreement`) and its mirror symmetry (about vertical planes when the cameras
    are level, else about every plane; :mod:`miner_core.recon.symmetry`); the mesh and cameras moved back into
    the frame of the given cameras (``centre``) and each image's own pixel frame."""
    res = opt.result
    fm = extract_mesh(res.field, frame.masks, res.cameras)
    err = reprojection_error(res.field, frame.masks, res.cameras, fm.ious, loss=opt.image_losses)
    agree = view_agreement(frame.masks, res.cameras, res.field.bound) if len(res.cameras) >= 3 else None
    # about vertical planes when the cameras are level, else about every plane (rolled photographs give no up)
    symmetry = mirror_asymmetry(fm.mesh, cameras_up(np.stack([c.R for c in res.cameras])))
    mesh, out_cams = fm.mesh, res.cameras
    if centre is not None:
        mesh = mesh.copy()
        mesh.apply_translation(centre)
        out_cams = shift_cameras(res.cameras, -centre)
    out_cams = [rescale_camera(c, frame.full_width, frame.full_height) for c in out_cams]
    if any(frame.fits):  # the photos of other sizes: their own pixel frames
        out_cams = [c if f is None else camera_to_photo(c, f) for c, f in zip(out_cams, frame.fits, strict=True)]
    return ScoredShape(mesh, out_cams, fm, err, agree, symmetry)


def fitted_images(inputs: ClusterInputs) -> dict[str, list[FittedImage]]:
    """The report's ``fitted`` (the photos fitted into the common frame, with their size and crop), or nothing
    when every photo had the frame's size."""
    pairs = zip(inputs.stems, inputs.fits or [None] * len(inputs.stems), strict=True)
    fitted = [FittedImage(file=s, size=f.size, crop=f.crop) for s, f in pairs if f]
    return {"fitted": fitted} if fitted else {}


def write_outputs(out: Path, stems: list[str], shape: ScoredShape, report: ClusterReport) -> ClusterOutputs:
    """``mesh.ply``, ``mesh.glb``, ``cameras.json`` and ``report.json`` in ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    ply = save_mesh(shape.mesh, out / "mesh.ply")
    glb = save_mesh(shape.mesh, out / "mesh.glb")
    cams_json = out / "cameras.json"
    cams = [{"file": s, **c.to_json()} for s, c in zip(stems, shape.cameras, strict=True)]
    cams_json.write_text(json.dumps({"images": cams}, indent=1))
    rep = out / "report.json"
    rep.write_text(json.dumps(report.to_json(), indent=1))
    return ClusterOutputs(ply, glb, cams_json, rep, report)


@dataclass(frozen=True)
class ClusterSource:
    """Where a cluster's images, masks and camera source are (:func:`read_cluster`)."""

    folder: Path
    masks_dir: Path
    cameras_file: Path | None
    keypoints_file: Path | None

    def may_fall_back(self, backbone: Any, keypoint_source: str, fallback: Any) -> bool:
        """Whether a cluster whose co-part keypoints from ``backbone`` fail may take ``fallback``'s: no cameras
        or keypoints file, co-part keypoints asked for (or ``auto``), and another backbone."""
        return (backbone is not None and self.cameras_file is None and self.keypoints_file is None
                and keypoint_source in ("copart", "auto") and fallback.name != backbone.name)  # fmt: skip


@dataclass(frozen=True)
class StartOptions:
    """The camera options of :func:`reconstruct_cluster` that :func:`start_cluster` applies."""

    cfg: ReconConfig
    z: float
    camera_prior: str
    pose_search: bool
    max_side: int | None


def start_cluster(
    where: ClusterSource, opts: StartOptions, backbone: Any, keypoint_source: str, fallbacks: list[dict[str, Any]]
) -> tuple[ClusterInputs, WorkingFrame, CameraStart, ReconConfig]:
    """Read the cluster and start its cameras: the inputs, the working frame, the start and the bundle
    adjustment's settings as they apply (point tracks that ``auto`` chose keep their cameras as they are)."""
    cfg, camera_prior, pose_search = opts.cfg, opts.camera_prior, opts.pose_search
    # the common frame no smaller than the working size, which shrinks it further
    frame_max = None if opts.max_side is None else max(COMMON_MAX_SIDE, opts.max_side)
    inputs = read_cluster(where.folder, where.masks_dir, where.cameras_file, where.keypoints_file, backbone,
                          keypoint_source, frame_max)  # fmt: skip
    frame = working_frame(inputs, opts.max_side)
    if keypoint_source == "auto" and inputs.source == "points":
        # the tracks' cameras as they are: measured on the dino, the silhouettes' refinement turns them 1.3 ->
        # 3.2 deg off (F1 0.970 -> 0.909), and the upright prior does not hold for rolled photographs
        camera_prior, pose_search = "none", False
        cfg = replace(cfg, optimize_rotation=False, optimize_translation=False, optimize_focal=False)
    if inputs.cameras is not None:
        return inputs, frame, start_from_cameras(inputs.cameras, frame), cfg
    start = start_from_keypoints(inputs, frame, cfg, opts.z, camera_prior, pose_search, fallbacks)
    return inputs, frame, start, cfg


def reconstruct_cluster(
    folder: Path,
    out: Path,
    cfg: ReconConfig,
    masks_dir: Path | None = None,
    cameras_file: Path | None = None,
    keypoints_file: Path | None = None,
    z: float = 5.0,
    progress: Progress | None = None,
    backbone: Any = None,
    fallbacks: list[dict[str, Any]] | None = None,
    camera_prior: str = "upright",
    pose_search: bool = True,
    max_side: int | None = 160,
    keypoint_source: str = "copart",
    keypoint_fallback: Any = None,
) -> ClusterOutputs:
    """Reconstruct one cluster and write its outputs to ``out`` (see the module docstring). ``backbone``
    (a :class:`~miner_core.features.backbones.Backbone`) is needed when neither file is given; when its co-part
    keypoints give no cameras (too few parts seen in enough views to factorize, too few views with three),
    ``keypoint_fallback`` (another Backbone: the mining run's is the silhouette stand-in) gives them instead,
    logged and recorded as a fallback in the report's ``init``.
    ``camera_prior`` (:data:`~miner_core.geometry.priors.CAMERA_PRIORS`) shapes the cameras initialised from
    keypoints; with ``pose_search`` and the upright prior, the silhouettes also settle the depth reversal and
    choose the views' poses among their keypoint hypotheses, alternated with the bundle adjustment
    (:mod:`miner_core.recon.pose_search`). Resize policy: the reconstruction works on the masks resized so
    that the longer side is at most ``max_side`` pixels (None: as they are; cameras and keypoints are mapped
    with :func:`~miner_core.geometry.frame.pixel_scale_matrix`), and writes cameras in each image's own pixel
    frame. ``keypoint_source`` (:data:`~miner_core.geometry.priors.KEYPOINT_SOURCES`) says where a cluster with
    neither file gets its tracks: the co-part keypoints (the paper's), or point tracks for photographs of one
    object."""
    if cameras_file is not None and keypoints_file is not None:
        raise InputError("--cameras/--keypoints", "give at most one of them")
    check_camera_prior(camera_prior, "--camera-prior")
    t0 = time.perf_counter()
    where = ClusterSource(folder, masks_dir or folder.parent / "masks", cameras_file, keypoints_file)
    opts = StartOptions(cfg, z, camera_prior, pose_search, max_side)
    try:
        inputs, frame, start, cfg = start_cluster(where, opts, backbone, keypoint_source, list(fallbacks or []))
    except InputError as e:
        if keypoint_fallback is None or not where.may_fall_back(backbone, keypoint_source, keypoint_fallback):
            raise
        log.warning("%s; co-part keypoints from %s instead", e, keypoint_fallback.name)
        why = asdict(Fallback("keypoints", backbone.name, keypoint_fallback.name, str(e)))
        inputs, frame, start, cfg = start_cluster(where, opts, keypoint_fallback, "copart", [*(fallbacks or []), why])
    t_init = time.perf_counter() - t0
    opt = optimise(start, frame, cfg, inputs.stems, progress)
    t1 = time.perf_counter()
    shape = mesh_and_score(opt, frame, start.centre)
    err, agree = shape.error, shape.agreement
    unexplained = [None] * len(inputs.stems) if agree is None else [float(u) for u in agree.unexplained]
    report = ClusterReport(
        images=[
            ImageScore(file=s, reprojection_loss=float(lo), one_minus_iou=float(oi), unexplained=u)
            for s, lo, oi, u in zip(inputs.stems, err.loss, err.one_minus_iou, unexplained, strict=True)
        ],
        cluster=ClusterScore(
            reprojection_loss=err.cluster_loss,
            one_minus_iou=err.cluster_one_minus_iou,
            mesh_level=shape.field_mesh.level,
            faces=len(shape.field_mesh.mesh.faces),
            views_disagreeing=None if agree is None else agree.fraction_disagreeing,
            mirror_asymmetry=None if shape.symmetry is None else round(shape.symmetry.asymmetry, 6),
        ),
        init=start.init,
        timings_s=Timings(init=t_init, optimise=opt.result.seconds, mesh_and_score=time.perf_counter() - t1),
        working_size=(frame.width, frame.height),
        image_size=(frame.full_width, frame.full_height),
        device=opt.result.device,
        settings=asdict(cfg),
        **fitted_images(inputs),
    )
    return write_outputs(out, inputs.stems, shape, report)
