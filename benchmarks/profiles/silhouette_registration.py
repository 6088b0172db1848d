"""Profile: placing the views that point tracks leave out by their silhouettes against the hull of the views
they placed (the method below), and the keep rule's margin.

Synthetic worlds (chosen on): the ladder's worlds (``ladder_world``: mixed textures, occluders, junk) of
seeds 601 and 602 at 128 px, 6 shapes x 12 views. For each instance the even views are "placed" with their
true cameras (what point tracks give a photographed object, to a degree), the odd ones registered. Figures:
each registered view's rotation error against its true camera (the placed views fix the frame: no
alignment), and F1@0.05 against the true mesh of the visual hull of the placed views alone, with the
registered views each margin keeps, with all of them, and with all views at their true cameras.

Middlebury-dino (reported on, never chosen on): the 11 views point tracks place (their cameras as the
pipeline estimates them), the 13 others registered; rotation errors after the placed views' alignment to
the truth, and the F1 of the field (``reconstruct_cluster`` with the cameras frozen, as the point-track path
keeps them) against the hull of all 24 true cameras.

Run: ``python benchmarks/profiles/silhouette_registration.py synth 601 602`` and ``... dino``; writes
``silhouette-registration-<what>.json`` beside this file.

The method (measured here, left out of the package: ``silhouette-registration.md``):

Place the views that point tracks left out by their silhouettes against the shape of the views they placed.

Beyond the paper. Incremental structure from motion places the photographs that share enough verified point
tracks (:mod:`miner_core.geometry.incremental`); the others see the object from sides with no verified
matches to them and are left out (the dino: 13 of 24). Once the placed views fix a shape, a left-out view's
silhouette says much about its pose: the search is over the pose of one view against a fixed shape, not
over every camera and the shape at once (from the true cameras turned by 30 degrees, that joint bundle
adjustment ends 25 degrees off: ``benchmarks/profiles/camera-basin.md``).

1. **Shape.** The visual hull of the placed views (their cameras and masks;
   :func:`~miner_core.geometry.voxels.visual_hull`) on a ``resolution``^3 grid around the point they look
   at. Its surface voxels stand for it: their splats cover the whole silhouette (the front and the back of
   the surface project over its interior).
2. **Coarse search.** The hull seen orthographically from ``directions`` viewing directions (a Fibonacci
   sphere, about 4.5 degrees apart for 2000), each silhouette moved to its centroid and scaled by its RMS
   radius onto a ``size`` x ``size`` grid; the view's mask, normalised alike, turned by ``rolls`` in-plane
   angles. The IoU of every pair ranks the rotations, and the ``candidates`` best at least
   ``separation_deg`` apart go on.
3. **Refinement.** Each candidate becomes a perspective camera with the placed views' intrinsics (depth
   from the ratio of the RMS radii, the hull's silhouette centroid on the mask's), and its six pose
   parameters are refined by Nelder-Mead on 1 - IoU between the mask and the hull's footprint
   (:func:`~miner_core.recon.agreement.footprint`).
4. **Choice: consistency.** A silhouette alone hardly tells a right pose from a wrong one (their IoUs differ
   by 0.01-0.03 on the dino: the hull of 11 views is fat). Carving decides better: the candidate kept is the
   one whose view, carved into the hull together with the placed views, leaves their silhouettes best
   explained (the mean IoU of each placed mask with the new hull's footprint): a wrong pose carves away
   what they see.
5. **Keep rule: the other views.** With every left-out view at its chosen pose, each is held out in turn and
   the hull of all the others (placed and registered) is carved; a registered view is kept only when that
   hull explains its silhouette (IoU) within ``keep_margin`` of the median placed view's, held out alike.
   The others, placed to agree, leave a wrong pose's silhouette unexplained.

Rotations follow the OpenCV camera frame of :mod:`miner_core.geometry.cameras` (world to camera);
silhouettes are (H, W) bool in the views' common pixel frame.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy.ndimage import binary_erosion
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from miner_core.bench.ladder import ladder_world
from miner_core.evaluation.oracle import visual_hull
from miner_core.geometry.cameras import Camera
from miner_core.geometry.frame import shift_cameras, silhouette_centre
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.metrics.cameras import silhouette_iou
from miner_core.metrics.shape import evaluate_shape
from miner_core.recon.agreement import _footprint as footprint
from miner_core.recon.optimize import object_radius

F64 = NDArray[np.float64]
Mask = NDArray[np.bool_]


@dataclass(frozen=True)
class RegistrationConfig:
    """Settings of :func:`register_views` (module docstring for each step)."""

    resolution: int = 64
    directions: int = 2000
    rolls: int = 72
    size: int = 48
    candidates: int = 8
    separation_deg: float = 15.0
    iters: int = 300
    keep_margin: float = 0.05


@dataclass(frozen=True)
class HullShape:
    """A visual hull as its surface voxels: ``points`` (N, 3) world coordinates of their centres, ``voxel``
    their side (world units), ``centre`` (3,) the point its views look at, ``extent`` its grid's half-side."""

    points: F64
    voxel: float
    centre: F64
    extent: float


@dataclass(frozen=True)
class Registration:
    """One view placed by its silhouette.

    Attributes:
        camera: its camera (OpenCV, world to camera, the placed views' intrinsics and world frame); None when
            no pose of it leaves the placed views' hull.
        iou: IoU of its mask with the placed views' hull under ``camera``.
        consistency: mean IoU of the placed views' masks with the hull they carve with this view.
        explained: IoU of its mask with the hull of all the other views (placed and registered).
        kept: whether it goes into the reconstruction (the keep rule).
        reason: why not, when it does not.
    """

    camera: Camera | None
    iou: float
    consistency: float
    explained: float
    kept: bool
    reason: str | None = None


@dataclass(frozen=True)
class RegisteredViews:
    """Result of :func:`register_views`: one :class:`Registration` per new view, in order, the median
    held-out IoU of the placed views (the keep rule's reference) and the seconds taken."""

    registrations: list[Registration]
    placed_explained: float
    seconds: float


def hull_shape(masks: Sequence[Mask], cameras: Sequence[Camera], resolution: int = 64,
               extent: float | None = None, centre: F64 | None = None) -> HullShape:  # fmt: skip
    """The visual hull of ``masks`` (H, W) bool seen by ``cameras`` on a ``resolution``^3 grid of half-side
    ``extent`` (default 1.4 x the object's radius) around ``centre`` (default: the point they look at);
    ValueError when it is empty."""
    c = silhouette_centre(masks, cameras) if centre is None else centre
    shifted = shift_cameras(cameras, c)
    ext = 1.4 * object_radius(masks, shifted) if extent is None else extent
    occ = visual_hull(masks, shifted, resolution=resolution, extent=ext)
    if not occ.occupancy.any():
        raise ValueError("the visual hull is empty: the views' cameras do not agree")
    surface = occ.occupancy & ~binary_erosion(occ.occupancy, border_value=0)
    return HullShape(occ.centers()[surface.ravel()] + c, occ.voxel, c, ext)


def fibonacci_directions(n: int) -> F64:
    """(n, 3) unit vectors spread evenly over the sphere (the Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    polar = np.arccos(1 - 2 * k / n)
    azimuth = np.pi * (1 + 5**0.5) * k
    return np.stack([np.cos(azimuth) * np.sin(polar), np.sin(azimuth) * np.sin(polar), np.cos(polar)], 1)


def look_rotation(d: F64) -> F64:
    """(3, 3) world-to-camera rotation whose optical axis (camera z) is the unit vector ``d`` (world)."""
    a = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(a, d)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(d, x), d])


def roll_rotation(angle: float) -> F64:
    """The turn about the optical axis of a camera whose image, turned by ``angle`` (radians) as
    ``cv2.getRotationMatrix2D`` turns it (counter-clockwise on screen, rows down), is a template's: that
    template camera's rotation ``R`` becomes ``roll_rotation(angle) @ R``."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class _Moments:
    cy: float
    cx: float
    rms: float


def _moments(sil: Mask) -> _Moments:
    ii, jj = np.nonzero(sil)
    cy, cx = float(ii.mean()), float(jj.mean())
    return _Moments(cy, cx, float(np.sqrt(((ii - cy) ** 2 + (jj - cx) ** 2).mean())))


def _normalised(sil: Mask, m: _Moments, size: int, roll: float = 0.0) -> NDArray[np.float32]:
    """``sil`` with its centroid at the grid's centre, its RMS radius ``size / 5``, turned by ``roll``."""
    scale = size / 5 / max(m.rms, 1e-9)
    M = cv2.getRotationMatrix2D((m.cx, m.cy), float(np.degrees(roll)), scale)
    M[0, 2] += size / 2 - m.cx
    M[1, 2] += size / 2 - m.cy
    flags = cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR
    return np.asarray(cv2.warpAffine(sil.astype(np.float32), M, (size, size), flags=flags), np.float32)


@dataclass(frozen=True)
class Templates:
    """The hull's normalised orthographic silhouettes: ``rotations`` (D, 3, 3), ``images`` (D, size^2),
    ``offsets`` (D, 2) each silhouette's centroid in the camera's x, y (world units, from the hull's centre),
    ``rms`` (D,) its RMS radius (world units)."""

    rotations: F64
    images: NDArray[np.float32]
    offsets: F64
    rms: F64
    size: int


def templates(shape: HullShape, directions: int, size: int, canvas: int = 128) -> Templates:
    """The hull seen from ``directions`` viewing directions (module docstring, 2)."""
    pts = shape.points - shape.centre
    ext = 1.05 * float(np.linalg.norm(pts, axis=1).max())
    px = (canvas - 1) / (2 * ext)  # canvas pixels per world unit
    r = max(1, int(np.ceil(shape.voxel * px * 0.87)))
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    rots, imgs, offs, rms = [], [], [], []
    for d in fibonacci_directions(directions):
        R = look_rotation(d)
        q = pts @ R.T
        img = np.zeros((canvas, canvas), np.uint8)
        img[np.round((q[:, 1] + ext) * px).astype(int), np.round((q[:, 0] + ext) * px).astype(int)] = 1
        sil = cv2.morphologyEx(img, cv2.MORPH_CLOSE, disc).astype(bool)
        m = _moments(sil)
        rots.append(R)
        imgs.append(_normalised(sil, m, size).ravel())
        offs.append([m.cx / px - ext, m.cy / px - ext])
        rms.append(m.rms / px)
    return Templates(np.array(rots), np.array(imgs), np.array(offs), np.array(rms), size)


def _angle_deg(a: F64, b: F64) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a @ b.T) - 1) / 2, -1.0, 1.0))))


def coarse_candidates(tpl: Templates, mask: Mask, rolls: int, candidates: int,
                      separation_deg: float) -> list[tuple[F64, int]]:  # fmt: skip
    """The ``candidates`` best (rotation, template index) by normalised IoU, at least ``separation_deg``
    apart (module docstring, 2)."""
    m = _moments(mask)
    angles = 2 * np.pi * np.arange(rolls) / rolls
    obs = np.stack([_normalised(mask, m, tpl.size, a).ravel() for a in angles])
    inter = obs @ tpl.images.T
    iou = inter / (obs.sum(1)[:, None] + tpl.images.sum(1)[None] - inter)
    picked: list[tuple[F64, int]] = []
    for flat in np.argsort(-iou, axis=None):
        a, b = divmod(int(flat), iou.shape[1])
        R = roll_rotation(angles[a]) @ tpl.rotations[b]
        if all(_angle_deg(R, p[0]) >= separation_deg for p in picked):
            picked.append((R, b))
            if len(picked) == candidates:
                break
    return picked


def initial_translation(R: F64, offset: F64, rms_world: float, mask: Mask, K: F64, centre: F64) -> F64:
    """The translation that puts the hull's silhouette centroid (``offset``, camera x, y from ``centre``) on
    the mask's and its RMS radius ``rms_world`` at the mask's (weak perspective at the centre's depth)."""
    m = _moments(mask)
    f = float(np.sqrt(K[0, 0] * K[1, 1]))
    z = f * rms_world / max(m.rms, 1e-9)
    tx = (m.cx - K[0, 2]) * z / K[0, 0] - offset[0]
    ty = (m.cy - K[1, 2]) * z / K[1, 1] - offset[1]
    return np.array([tx, ty, z]) - R @ centre


def refine_pose(shape: HullShape, mask: Mask, R0: F64, t0: F64, K: F64, iters: int) -> tuple[Camera, float]:
    """Nelder-Mead on 1 - IoU of ``mask`` with the hull's footprint, over a rotation vector (about the hull's
    centre) and a translation; the refined camera and its IoU."""
    h, w = mask.shape
    c = shape.centre
    depth = float((R0 @ c + t0)[2])

    def camera(x: F64) -> Camera:
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        # turned about the hull's centre: the centre keeps its place in the camera frame, then moves by x[3:]
        return Camera(R=R, t=R0 @ c + t0 - R @ c + x[3:], K=K, width=w, height=h)

    def cost(x: F64) -> float:
        return 1.0 - silhouette_iou(footprint(shape.points, camera(x), shape.voxel), mask)

    steps = np.array([0.05, 0.05, 0.05, 0.02 * depth, 0.02 * depth, 0.05 * depth])
    simplex = np.vstack([np.zeros(6), np.diag(steps)])
    res = minimize(cost, np.zeros(6), method="Nelder-Mead",
                   options={"initial_simplex": simplex, "maxfev": iters, "xatol": 1e-4, "fatol": 1e-5})  # fmt: skip
    return camera(res.x), 1.0 - float(res.fun)


def explained(masks: Sequence[Mask], cameras: Sequence[Camera], of: Sequence[int], frame: HullShape,
              resolution: int) -> list[float]:  # fmt: skip
    """For each view index in ``of``: IoU of its mask with the footprint of the hull the other views carve
    (on ``frame``'s grid, centre and extent)."""
    out = []
    for k in of:
        rest = [i for i in range(len(masks)) if i != k]
        hull = hull_shape([masks[i] for i in rest], [cameras[i] for i in rest], resolution, frame.extent, frame.centre)
        out.append(silhouette_iou(footprint(hull.points, cameras[k], hull.voxel), masks[k]))
    return out


def _best_pose(shape: HullShape, tpl: Templates, masks: Sequence[Mask], cameras: Sequence[Camera], mask: Mask,
               cfg: RegistrationConfig) -> tuple[Camera, float, float]:  # fmt: skip
    """The view's refined candidate whose carving leaves the placed views best explained (steps 2-4):
    its camera, own IoU and that consistency."""
    K = cameras[0].K
    best: tuple[Camera, float, float] | None = None
    for R, b in coarse_candidates(tpl, mask, cfg.rolls, cfg.candidates, cfg.separation_deg):
        t = initial_translation(R, tpl.offsets[b], float(tpl.rms[b]), mask, K, shape.centre)
        cam, iou = refine_pose(shape, mask, R, t, K, cfg.iters)
        try:
            carved = hull_shape([*masks, mask], [*cameras, cam], cfg.resolution, shape.extent, shape.centre)
        except ValueError:  # this pose carves everything away
            continue
        fit = float(np.mean([silhouette_iou(footprint(carved.points, c, carved.voxel), m)
                             for c, m in zip(cameras, masks, strict=True)]))  # fmt: skip
        if best is None or fit > best[2]:
            best = (cam, iou, fit)
    if best is None:
        raise ValueError("no pose of the view leaves the placed views' hull")
    return best


def register_views(masks: Sequence[Mask], cameras: Sequence[Camera], new_masks: Sequence[Mask],
                   cfg: RegistrationConfig = RegistrationConfig()) -> RegisteredViews:  # fmt: skip
    """Place each of ``new_masks`` (H, W) bool against the hull of the placed views (``masks`` and
    ``cameras``, which share the common frame and its intrinsics), then apply the keep rule (module docstring).
    A view no pose of which leaves the hull is not kept. ValueError when a new mask is empty."""
    t0 = time.perf_counter()
    if any(not m.any() for m in new_masks):
        raise ValueError("a left-out view's mask is empty")
    shape = hull_shape(masks, cameras, cfg.resolution)
    tpl = templates(shape, cfg.directions, cfg.size)
    chosen: list[tuple[Camera, float, float] | None] = []
    for m in new_masks:
        try:
            chosen.append(_best_pose(shape, tpl, masks, cameras, m, cfg))
        except ValueError:
            chosen.append(None)
    placed = [c for c in chosen if c is not None]
    new_ok = [m for m, c in zip(new_masks, chosen, strict=True) if c is not None]
    all_masks, all_cams = [*masks, *new_ok], [*cameras, *(c[0] for c in placed)]
    n = len(masks)
    ref = float(np.median(explained(all_masks, all_cams, range(n), shape, cfg.resolution)))
    mine = iter(explained(all_masks, all_cams, range(n, len(all_masks)), shape, cfg.resolution))
    regs = []
    for c in chosen:
        if c is None:
            regs.append(Registration(None, 0.0, 0.0, 0.0, False, "no pose of it leaves the placed views' hull"))
            continue
        e = next(mine)
        keep = e >= ref - cfg.keep_margin
        why = None if keep else (f"its silhouette: the other views' hull explains IoU {e:.3f} of it, "
                                 f"below {ref - cfg.keep_margin:.3f} (the placed views' median {ref:.3f} "
                                 f"less {cfg.keep_margin})")  # fmt: skip
        regs.append(Registration(c[0], c[1], c[2], e, keep, why))
    return RegisteredViews(regs, ref, time.perf_counter() - t0)


# ---- the profile

HERE = Path(__file__).resolve().parent
MARGINS = (0.0, 0.02, 0.05, 0.1, 1.0)


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(a @ b.T) - 1) / 2, -1.0, 1.0))))


def hull_f1(masks: list[np.ndarray], cams: list[Camera], gt) -> float:
    mesh = visual_hull(masks, cams).to_mesh()
    return round(float(evaluate_shape(mesh, gt, align=False).f1), 4)


def synth(seeds: list[int]) -> dict:
    rows, cfg = [], RegistrationConfig()
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            scene = ladder_world(Path(tmp) / "w", seed, 128, shapes=6, views=12)
            for inst in scene.truth.instances:
                ims = scene.images_of(inst.id)
                masks = [read_mask(scene.path(im.mask)) for im in ims]
                cams = [scene.camera(im) for im in ims]
                gt = load_mesh(scene.path(inst.mesh))
                P, L = list(range(0, len(ims), 2)), list(range(1, len(ims), 2))
                t0 = time.time()
                reg = register_views([masks[i] for i in P], [cams[i] for i in P], [masks[i] for i in L], cfg)
                row = {"seed": seed, "instance": inst.id, "family": inst.family, "seconds": round(time.time() - t0, 1),
                       "placed_explained": round(reg.placed_explained, 4),
                       "registered": [{"err_deg": None if r.camera is None
                                       else round(angle_deg(r.camera.R, cams[i].R), 1),
                                       "explained": round(r.explained, 4), "iou": round(r.iou, 4)}
                                      for i, r in zip(L, reg.registrations, strict=False)],
                       "f1_placed": hull_f1([masks[i] for i in P], [cams[i] for i in P], gt),
                       "f1_all_true": hull_f1(masks, cams, gt)}
                for margin in MARGINS:
                    keep = [(i, r) for i, r in zip(L, reg.registrations, strict=False)
                            if r.camera is not None and r.explained >= reg.placed_explained - margin]
                    row[f"f1_margin_{margin}"] = hull_f1([masks[i] for i in P] + [masks[i] for i, _ in keep],
                                                         [cams[i] for i in P] + [r.camera for _, r in keep], gt)
                    row[f"kept_margin_{margin}"] = len(keep)
                print(json.dumps(row), flush=True)
                rows.append(row)
    summary = {k: round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0] if k.startswith(("f1_", "kept_"))}
    errs = [v["err_deg"] for r in rows for v in r["registered"] if v["err_deg"] is not None]
    summary["registered_err_median_deg"] = float(np.median(errs))
    summary["registered_within_10deg"] = round(float(np.mean(np.array(errs) <= 10)), 3)
    return {"seeds": seeds, "summary": summary, "rows": rows}


def dino() -> dict:
    import dataclasses

    from miner_core.bench.real import dino_set, load_cameras, reference_hull
    from miner_core.geometry.frame import pixel_scale_matrix
    from miner_core.io.images import resize_mask
    from miner_core.metrics.cameras import rotation_errors
    from miner_core.recon.cluster_reconstruction import (
        read_cluster,
        reconstruct_cluster,
        start_from_keypoints,
        working_frame,
    )
    from miner_core.recon.optimize import ReconConfig

    d = dino_set()
    stems, gt = load_cameras(d / "cameras.json", d / "images")
    truth = dict(zip(stems, gt, strict=True))
    full = {s: read_mask(d / "masks" / f"{s}.png") for s in stems}
    ref = reference_hull([full[s] for s in stems], gt)
    inputs = read_cluster(d / "images", d / "masks", keypoint_source="points")
    frame = working_frame(inputs, 160)
    start = start_from_keypoints(inputs, frame, ReconConfig(), 5.0, "none", False, [])
    placed, left = inputs.stems, [lo.file for lo in inputs.left_out]
    size = (frame.width, frame.height)
    t0 = time.time()
    reg = register_views(frame.masks, start.cameras, [resize_mask(full[s], size) for s in left])
    seconds = time.time() - t0
    cams = dict(zip(placed, start.cameras, strict=True))
    al = rotation_errors(np.stack([cams[s].R for s in placed]), np.stack([truth[s].R for s in placed]), robust=True)
    F = np.diag([1.0, 1.0, -1.0])

    def err(R: np.ndarray, s: str) -> float:
        return angle_deg(F @ R @ F if al.reflected else R, truth[s].R @ al.A)

    rows = [{"file": s, "err_deg": None if r.camera is None else round(err(r.camera.R, s), 1),
             "explained": round(r.explained, 4), "iou": round(r.iou, 4), "kept": r.kept}
            for s, r in zip(left, reg.registrations, strict=True)]
    for r in rows:
        print(json.dumps(r), flush=True)
    frozen = dataclasses.replace(ReconConfig(), optimize_rotation=False, optimize_translation=False,
                                 optimize_focal=False)
    back = np.linalg.inv(pixel_scale_matrix(frame.width / inputs.width, frame.height / inputs.height))

    def field_f1(names: list[str], cs: list[Camera]) -> float:
        with tempfile.TemporaryDirectory() as tmp:
            listing = [{"file": f"{n}.png", "R": c.R.tolist(), "t": c.t.tolist(), "K": (back @ c.K).tolist()}
                       for n, c in zip(names, cs, strict=True)]
            (Path(tmp) / "cameras.json").write_text(json.dumps({"images": listing}))
            o = reconstruct_cluster(d / "images", Path(tmp) / "out", frozen, masks_dir=d / "masks",
                                    cameras_file=Path(tmp) / "cameras.json")
            return round(float(evaluate_shape(load_mesh(o.mesh_ply), ref, align=True).f1), 4)

    kept = [(s, r.camera) for s, r in zip(left, reg.registrations, strict=True) if r.kept and r.camera is not None]
    every = [(s, r.camera) for s, r in zip(left, reg.registrations, strict=True) if r.camera is not None]
    out = {"placed": len(placed), "left_out": len(left), "kept": len(kept), "seconds": round(seconds, 1),
           "placed_explained": round(reg.placed_explained, 4),
           "f1_placed": field_f1(placed, [cams[s] for s in placed]),
           "f1_kept": field_f1(placed + [s for s, _ in kept], [cams[s] for s in placed] + [c for _, c in kept]),
           "f1_all_registered": field_f1(placed + [s for s, _ in every],
                                         [cams[s] for s in placed] + [c for _, c in every])}
    errs = [r["err_deg"] for r in rows if r["err_deg"] is not None]
    out["registered_err_median_deg"] = float(np.median(errs))
    out["kept_err_deg"] = [r["err_deg"] for r in rows if r["kept"]]
    return {"summary": out, "rows": rows}


if __name__ == "__main__":
    what = sys.argv[1]
    out = synth([int(s) for s in sys.argv[2:]]) if what == "synth" else dino()
    (HERE / f"silhouette-registration-{what}.json").write_text(json.dumps(out, indent=1))
    print(json.dumps(out["summary"], indent=1))
