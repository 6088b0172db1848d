"""The reprojected silhouette drawn over an image, against the rasterised silhouette it must tint, and the
demo's choice of a cluster's posed images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from PIL import Image

from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.pipeline.demo import reprojections
from miner_core.render.overlay import overlay, overlay_png
from miner_core.render.shading import silhouette


def _camera(size: int = 64) -> Camera:
    R, t = look_at(np.array([0.0, 0.5, 2.5]), np.zeros(3))
    return Camera(R=R, t=t, K=intrinsics(70.0, size, size), width=size, height=size)


def test_overlay_tints_exactly_the_silhouette_inside_its_outline() -> None:
    mesh, cam = trimesh.creation.box(extents=(0.6, 0.5, 0.4)), _camera()
    img = np.full((64, 64, 3), 100, np.uint8)
    out = overlay(img, mesh, cam.R, cam.t, cam.K, color=(0, 200, 255))
    sil = silhouette(np.asarray(mesh.vertices), np.asarray(mesh.faces), cam)
    assert 200 < sil.sum() < 64 * 64 / 2
    changed = np.any(out != img, axis=2)
    assert not changed[~_dilated(sil)].any()  # nothing drawn away from the silhouette (outline antialiasing only)
    inner = _eroded(sil)
    np.testing.assert_array_equal(out[inner], np.round([65.0, 65 + 70, 65 + 89.25]).astype(np.uint8)[None].repeat(
        inner.sum(), 0))  # fmt: skip  # 0.65 * 100 + 0.35 * colour


def test_a_large_photo_is_drawn_smaller_with_its_camera() -> None:
    """A 2400 x 1800 photo comes back 1024 x 768 with the silhouette where the camera scaled by 1024 / 2400
    puts it (:func:`~miner_core.geometry.frame.pixel_scale_matrix`), not where the photo's own camera would."""
    import cv2

    mesh = trimesh.creation.box(extents=(0.6, 0.5, 0.4))
    R, t = look_at(np.array([0.0, 0.5, 2.5]), np.zeros(3))
    big = Camera(R=R, t=t, K=intrinsics(2600.0, 2400, 1800), width=2400, height=1800)
    ok, png = cv2.imencode(".png", np.full((1800, 2400, 3), 100, np.uint8))
    out = cv2.imdecode(np.frombuffer(overlay_png(png.tobytes(), mesh, R, t, big.K), np.uint8), cv2.IMREAD_COLOR)
    assert ok and out.shape == (768, 1024, 3)
    s = 1024 / 2400
    K = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]]) @ big.K
    want = silhouette(np.asarray(mesh.vertices), np.asarray(mesh.faces), Camera(R=R, t=t, K=K, width=1024, height=768))
    changed = np.any(out != 100, axis=2)
    assert want.sum() > 5000 and (changed & want).sum() / (changed | want).sum() > 0.97


def _dilated(m: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.dilate(m.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)


def _eroded(m: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.erode(m.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)


def test_reprojections_take_the_first_posed_images_of_the_cluster(tmp_path: Path) -> None:
    cam, mesh = _camera(), trimesh.creation.icosphere(radius=0.3)
    pose = {"R": cam.R.tolist(), "t": cam.t.tolist(), "K": cam.K.tolist()}
    images = []
    for k, (cluster, posed) in enumerate([(0, True), (0, False), (1, True), (0, True), (0, True), (0, True)]):
        Image.fromarray(np.full((64, 64, 3), 20 * k, np.uint8)).save(tmp_path / f"im{k}.png")
        images.append({"file": f"im{k}.png", "cluster": cluster, "pose": pose if posed else None})
    tiles = reprojections({"images": images[::-1]}, 0, mesh, tmp_path, count=3)
    assert len(tiles) == 3 and all(t.shape == (64, 64, 3) for t in tiles)
    # im0, im3, im4 (im1 has no pose, im2 is another cluster): each its own image under the tint
    centre = [int(t[32, 32, 0]) for t in tiles]
    assert centre == [round(0.65 * v) for v in (0, 60, 80)]
