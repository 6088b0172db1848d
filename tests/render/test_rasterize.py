"""The rasteriser against a naive per-pixel ray-triangle reference (pytorch3d style)."""

from __future__ import annotations

import importlib

import numpy as np
import pytest
import trimesh

from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.render import rasterize


def naive_raster(V: np.ndarray, F: np.ndarray, cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    """Depth (camera z) and face per pixel by Möller–Trumbore on every triangle, pixel by pixel."""
    depth = np.full((cam.height, cam.width), np.inf)
    face = np.full((cam.height, cam.width), -1)
    Kinv = np.linalg.inv(cam.K)
    Vc = cam.to_camera(V)
    for i in range(cam.height):
        for j in range(cam.width):
            d = Kinv @ np.array([j, i, 1.0])  # ray in camera frame, z component 1
            for f, (a, b, c) in enumerate(Vc[F]):
                e1, e2 = b - a, c - a
                p = np.cross(d, e2)
                det = e1 @ p
                if abs(det) < 1e-14:
                    continue
                s = -a
                u = (s @ p) / det
                q = np.cross(s, e1)
                v = (d @ q) / det
                tt = (e2 @ q) / det
                if u >= 0 and v >= 0 and u + v <= 1 and tt > 0:
                    z = tt * d[2]
                    if z < depth[i, j]:
                        depth[i, j], face[i, j] = z, f
    return depth, face


def _scene(seed: int) -> tuple[np.ndarray, np.ndarray, Camera]:
    rng = np.random.default_rng(seed)
    box = trimesh.creation.box(extents=(0.6, 0.4, 0.5))
    tris = rng.uniform(-0.5, 0.5, size=(6, 3, 3))
    V = np.concatenate([box.vertices, tris.reshape(-1, 3)])
    F = np.concatenate([box.faces, len(box.vertices) + np.arange(18).reshape(6, 3)])
    R, t = look_at(np.array([1.2, 0.9, -1.6]), np.zeros(3))
    return V, F, Camera(R, t, intrinsics(28.0, 24, 20), 24, 20)


class TestRasterize:
    def test_matches_naive_reference(self) -> None:
        for seed in range(3):
            V, F, cam = _scene(seed)
            r = rasterize(V, F, cam)
            depth, face = naive_raster(V, F, cam)
            np.testing.assert_array_equal(r.mask, face >= 0)
            hit = face >= 0
            np.testing.assert_allclose(r.depth[hit], depth[hit], rtol=1e-9)
            np.testing.assert_array_equal(r.face[hit], face[hit])

    def test_barycentrics_reconstruct_points(self) -> None:
        V, F, cam = _scene(0)
        r = rasterize(V, F, cam)
        pts = r.interpolate(V, F)[r.mask]
        np.testing.assert_allclose(cam.to_camera(pts)[:, 2], r.depth[r.mask], rtol=1e-9)
        np.testing.assert_allclose(r.bary[r.mask].sum(1), 1.0, atol=1e-12)
        # interpolated points project back to their own pixel centres
        ii, jj = np.nonzero(r.mask)
        np.testing.assert_allclose(cam.project(pts).uv, np.stack([jj, ii], 1), atol=1e-8)

    def test_chunking_gives_same_result(self, monkeypatch: pytest.MonkeyPatch) -> None:
        mod = importlib.import_module("miner_core.render.rasterize")
        V, F, cam = _scene(1)
        full = rasterize(V, F, cam)
        monkeypatch.setattr(mod, "_CHUNK", 7)
        small = rasterize(V, F, cam)
        np.testing.assert_array_equal(full.face, small.face)
        np.testing.assert_array_equal(full.depth, small.depth)

    def test_sphere_area(self) -> None:
        """A sphere's silhouette area matches the closed-form disc of angular radius asin(r/d)."""
        m = trimesh.creation.icosphere(5, radius=0.5)
        R, t = look_at(np.array([0.0, 0.0, -2.0]), np.zeros(3))
        f = 200.0
        cam = Camera(R, t, intrinsics(f, 256, 256), 256, 256)
        area = rasterize(m.vertices, m.faces, cam).mask.sum()
        # the silhouette of a sphere is an ellipse-free circle at the image centre: radius f tan(asin(r/d))
        rad = f * np.tan(np.arcsin(0.25))
        assert abs(area - np.pi * rad**2) / (np.pi * rad**2) < 0.01

    def test_empty_and_behind(self) -> None:
        V, F, cam = _scene(0)
        assert not rasterize(V, np.zeros((0, 3), np.int64), cam).mask.any()
        assert rasterize(V, F, cam).mask.any()
        R, t = look_at(cam.center, 2 * cam.center)  # same place, looking away: all behind the camera
        assert not rasterize(V, F, Camera(R, t, cam.K, cam.width, cam.height)).mask.any()
