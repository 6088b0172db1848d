"""Photos of several sizes in one cluster (`miner_core.recon.common_frame`): the frame's choice, the fit's
pixel map against the closed form of a resize and a crop, and a cluster whose photos were resized and widened
reconstructed from its true cameras as the same-size cluster is, with each photo's camera written back in
its own pixel frame."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from miner_core.evaluation.oracle import visual_hull
from miner_core.features.backbones import resolve_backbone
from miner_core.geometry.cameras import Camera, look_at
from miner_core.io.images import read_mask
from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import evaluate_shape
from miner_core.recon.cluster_reconstruction import read_cluster, reconstruct_cluster
from miner_core.recon.common_frame import (
    camera_to_common,
    camera_to_photo,
    common_size,
    fit_image,
    fit_pixels,
    points_to_common,
)
from miner_core.recon.optimize import ReconConfig
from miner_core.recon.report import ClusterReport
from miner_core.render.shading import silhouette
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world


def test_common_size_is_the_most_shared_else_the_median_aspect() -> None:
    assert common_size([(320, 240), (6000, 4500), (320, 240), (100, 300)]) == (320, 240)
    assert common_size([(640, 480)]) == (640, 480)
    # every size differs: the median aspect ratio (1.5 of 1.0, 1.5, 2.0), the first image with it
    assert common_size([(200, 200), (300, 200), (800, 400), (600, 400)]) == (300, 200)
    # at most COMMON_MAX_SIDE (1024) on the longer side, the aspect kept; None: as it is
    assert common_size([(4000, 3000), (4000, 3000), (320, 240)]) == (1024, 768)
    assert common_size([(4000, 3000)], max_side=None) == (4000, 3000)


def _camera(width: int, height: int) -> Camera:
    R, t = look_at(np.array([1.0, 1.5, 4.0]), np.zeros(3))
    K = np.array([[1.4 * width, 0, (width - 1) / 2], [0, 1.4 * width, (height - 1) / 2], [0, 0, 1]])
    return Camera(R=R, t=t, K=K, width=width, height=height)


def test_fit_maps_pixels_as_the_crop_and_resize_do() -> None:
    """A disc drawn in a 600 x 300 photo, fitted into a 150 x 150 frame: the crop is the 300 x 300 window
    centred on the disc (clamped to the photo), the map sends the disc's centre and radius where a crop and
    a resize by 0.5 send them, the fitted mask is the disc drawn there, and cameras go there and back."""
    photo = np.zeros((300, 600), np.uint8)
    cv2.circle(photo, (420, 140), 60, 1, -1)
    fit = fit_image((600, 300), photo.astype(bool), (150, 150))
    assert fit.crop == (270, 0, 300, 300)  # centred on x = 420 (window 270-569), the full height
    # closed form: u' = 0.5 (u - 270 + 0.5) - 0.5
    np.testing.assert_allclose(points_to_common(np.array([[420.0, 140.0], [270.0, 0.0]]), fit),
                               [[74.75, 69.75], [-0.25, -0.25]])  # fmt: skip
    got = fit_pixels(photo.astype(bool), fit, (150, 150), mask=True)
    want = np.zeros((150, 150), np.uint8)
    cv2.circle(want, (299, 279), 120, 1, -1, shift=2)  # centre (74.75, 69.75), radius 30, in quarter pixels
    assert got.shape == (150, 150)
    assert (got & want.astype(bool)).sum() / (got | want.astype(bool)).sum() > 0.95
    # clamped: a disc at the photo's left edge keeps the window inside the photo
    edge = np.zeros((300, 600), bool)
    edge[100:200, 0:50] = True
    assert fit_image((600, 300), edge, (150, 150)).crop == (0, 0, 300, 300)
    cam = _camera(600, 300)
    X = np.array([[0.1, 0.2, -0.3], [-0.4, 0.0, 0.2]])
    common = camera_to_common(cam, fit, (150, 150))
    np.testing.assert_allclose(common.project(X).uv, points_to_common(cam.project(X).uv, fit), atol=1e-9)
    back = camera_to_photo(common, fit)
    assert (back.width, back.height) == (600, 300)
    np.testing.assert_allclose(back.K, cam.K, atol=1e-9)


@pytest.fixture(scope="module")
def mixed_world(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, Path, dict[str, Camera]]:
    """A 6-view table at 64 px; in a copy, view 1 scaled to 160 x 160 and view 4 widened to 96 x 64 with
    background on its right, their masks alike and their cameras in their own pixels (the exact maps)."""
    out = tmp_path_factory.mktemp("mixed")
    generate_world(SynthConfig(shapes=1, views=6, size=64, seed=4, families=["table"]), out / "w")
    scene = load_scene(out / "w")
    mixed = out / "mixed"
    (mixed / "images").mkdir(parents=True)
    (mixed / "masks").mkdir()
    cams: dict[str, Camera] = {}
    for i, im in enumerate(scene.images_of(0)):
        stem = Path(im.file).stem
        rgb = cv2.imread(str(scene.path(im.file)))
        mask = read_mask(scene.path(im.mask)).astype(np.uint8) * 255
        cam = scene.camera(im)
        if i == 1:
            rgb = cv2.resize(rgb, (160, 160), interpolation=cv2.INTER_LINEAR)
            mask = cv2.resize(mask, (160, 160), interpolation=cv2.INTER_LINEAR)
            s = 160 / 64
            A = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])
            cam = Camera(R=cam.R, t=cam.t, K=A @ cam.K, width=160, height=160)
        if i == 4:
            rgb = np.concatenate([rgb, np.full((64, 32, 3), 128, np.uint8)], axis=1)
            mask = np.concatenate([mask, np.zeros((64, 32), np.uint8)], axis=1)
            cam = Camera(R=cam.R, t=cam.t, K=cam.K, width=96, height=64)
        cv2.imwrite(str(mixed / "images" / f"{stem}.png"), rgb)
        cv2.imwrite(str(mixed / "masks" / f"{stem}.png"), mask)
        cams[stem] = cam
    listing = {"images": [{"file": f"{s}.png", "R": c.R.tolist(), "t": c.t.tolist(), "K": c.K.tolist()}
                          for s, c in cams.items()]}  # fmt: skip
    (mixed / "cameras.json").write_text(json.dumps(listing))
    same = {"images": [{"file": im.file, "R": im.R, "t": im.t, "K": im.K} for im in scene.images_of(0)]}
    (out / "same.json").write_text(json.dumps(same))
    return out / "w", mixed, out / "same.json", cams


def test_mixed_sizes_read_into_the_frame_of_the_others(mixed_world: tuple[Path, Path, Path, dict]) -> None:
    """The fitted masks and cameras agree as the originals do: the visual hull of the mixed cluster's frame
    equals the same-size cluster's."""
    w, mixed, same, _ = mixed_world
    a = read_cluster(mixed / "images", mixed / "masks", cameras_file=mixed / "cameras.json")
    b = read_cluster(w / "images", w / "masks", cameras_file=same)
    assert (a.width, a.height) == (64, 64) and [f is not None for f in a.fits] == [0, 1, 0, 0, 1, 0]
    assert a.fits[4] is not None and a.fits[4].crop == (0, 0, 64, 64)  # the table's side of the widened photo
    for ma, mb, ca, cb in zip(a.masks, b.masks, a.cameras or [], b.cameras or [], strict=True):
        assert (ma ^ mb).sum() <= 0.02 * mb.sum()
        np.testing.assert_allclose(ca.K, cb.K, atol=1e-9)
    ha = visual_hull(a.masks, a.cameras or [], resolution=48).occupancy
    hb = visual_hull(b.masks, b.cameras or [], resolution=48).occupancy
    assert (ha ^ hb).sum() <= 0.02 * hb.sum()


def test_mixed_sizes_reconstruct_with_each_photos_camera(mixed_world: tuple[Path, Path, Path, dict],
                                                         tmp_path: Path) -> None:  # fmt: skip
    """Reconstructed from the given cameras, frozen: the same mesh (F1 against the same-size cluster's), each
    photo's camera back in its own pixels, and the report names the fitted photos."""
    w, mixed, same, cams = mixed_world
    cfg = ReconConfig(iters=150, optimize_rotation=False, optimize_translation=False, optimize_focal=False)
    a = reconstruct_cluster(mixed / "images", tmp_path / "a", cfg, cameras_file=mixed / "cameras.json")
    b = reconstruct_cluster(w / "images", tmp_path / "b", cfg, cameras_file=same)
    assert evaluate_shape(load_mesh(a.mesh_ply), load_mesh(b.mesh_ply), align=False).f1 > 0.9
    for e in json.loads(a.cameras_json.read_text())["images"]:
        # float32 precision: the frozen cameras pass through the bundle adjustment's tensors
        np.testing.assert_allclose(e["K"], cams[Path(e["file"]).stem].K, rtol=1e-6, atol=1e-6)
    rep = ClusterReport.model_validate_json(a.report_json.read_text())
    assert [(f.size, f.crop) for f in rep.fitted] == [((160, 160), (0, 0, 160, 160)), ((96, 64), (0, 0, 64, 64))]
    assert rep.image_size == (64, 64)


def test_mixed_sizes_with_estimated_cameras(mixed_world: tuple[Path, Path, Path, dict], tmp_path: Path) -> None:
    """No cameras given (co-part keypoints of the stand-in, no pose search): the mesh seen through each
    photo's written camera, at its own size, covers that photo's mask as well in the fitted photos as in the
    others (the camera is in the photo's pixels, not the frame's)."""
    _, mixed, _, cams = mixed_world
    backbone = resolve_backbone("silhouette").backbone
    out = reconstruct_cluster(mixed / "images", tmp_path / "o", ReconConfig(iters=200), backbone=backbone,
                              keypoint_source="copart", pose_search=False)  # fmt: skip
    mesh = load_mesh(out.mesh_ply)
    ious = {}
    for e in json.loads(out.cameras_json.read_text())["images"]:
        stem = Path(e["file"]).stem
        size = cams[stem]
        cam = Camera(R=np.array(e["R"]), t=np.array(e["t"]), K=np.array(e["K"]), width=size.width,
                     height=size.height)  # fmt: skip
        sil = silhouette(np.asarray(mesh.vertices), np.asarray(mesh.faces), cam)
        m = read_mask(mixed / "masks" / f"{stem}.png")
        ious[stem] = (sil & m).sum() / (sil | m).sum()
    stems = list(cams)
    fitted, others = [ious[stems[i]] for i in (1, 4)], [ious[stems[i]] for i in (0, 2, 3, 5)]
    assert min(fitted) > min(0.6, np.median(others) - 0.15), ious


def test_large_photos_work_in_a_smaller_frame(mixed_world: tuple[Path, Path, Path, dict], tmp_path: Path) -> None:
    """Every photo of the table scaled to 2048 x 2048: the cluster works in a 1024 frame (each photo fitted),
    the mask as the original's scaled, and each written camera is the photo's own (2048 px) camera."""
    w, _, same, _ = mixed_world
    big = tmp_path / "big"
    (big / "images").mkdir(parents=True)
    (big / "masks").mkdir()
    s = 2048 / 64
    A = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])
    entries = []
    for e in json.loads(same.read_text())["images"]:
        stem = Path(e["file"]).stem
        for sub, flag in (("images", cv2.INTER_LINEAR), ("masks", cv2.INTER_NEAREST)):
            name = Path(e["file"]).name if sub == "images" else f"{stem}.png"
            src, out = w / sub / name, big / sub / name
            cv2.imwrite(
                str(out), cv2.resize(cv2.imread(str(src), cv2.IMREAD_UNCHANGED), (2048, 2048), interpolation=flag)
            )
        entries.append({**e, "K": (A @ np.array(e["K"])).tolist()})
    (big / "cameras.json").write_text(json.dumps({"images": entries}))
    inputs = read_cluster(big / "images", big / "masks", cameras_file=big / "cameras.json")
    assert (inputs.width, inputs.height) == (1024, 1024) and all(f is not None for f in inputs.fits)
    small = read_cluster(w / "images", w / "masks", cameras_file=same)
    for m, ms in zip(inputs.masks, small.masks, strict=True):
        want = cv2.resize(ms.astype(np.uint8), (1024, 1024), interpolation=cv2.INTER_NEAREST).astype(bool)
        assert (m ^ want).sum() <= 0.02 * want.sum()
    cfg = ReconConfig(iters=100, optimize_rotation=False, optimize_translation=False, optimize_focal=False)
    got = reconstruct_cluster(big / "images", tmp_path / "o", cfg, cameras_file=big / "cameras.json")
    for e, want in zip(json.loads(got.cameras_json.read_text())["images"], entries, strict=True):
        np.testing.assert_allclose(e["K"], want["K"], rtol=1e-6, atol=1e-4)  # float32, as above
    assert got.report.image_size == (1024, 1024) and len(got.report.fitted) == 6
