"""Z-buffer rasterisation of triangle meshes on the CPU, vectorised in numpy.

Conventions: OpenCV camera (see :mod:`miner_core.geometry.cameras`); a pixel (row i, col j) is covered when its
centre ``(u, v) = (j, i)`` lies inside the projected triangle (edges inclusive); depth is the camera-frame
z of the surface point, interpolated perspective-correctly. Triangles with any vertex closer than
``near`` are dropped (objects are expected wholly in front of the camera).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera

# Number of (triangle, pixel) candidates evaluated at once; bounds memory (~50 bytes each).
_CHUNK = 2_000_000


@dataclass(frozen=True)
class Raster:
    """Per-pixel result of :func:`rasterize`.

    Attributes:
        depth: (H, W) float64 camera-frame z of the nearest surface, ``inf`` where nothing is hit.
        face: (H, W) int64 index of the visible face, -1 where nothing is hit.
        bary: (H, W, 3) float64 perspective-correct barycentric weights of the visible face's vertices.
    """

    depth: NDArray[np.float64]
    face: NDArray[np.int64]
    bary: NDArray[np.float64]

    @property
    def mask(self) -> NDArray[np.bool_]:
        """(H, W) True where the mesh covers the pixel."""
        return self.face >= 0

    def interpolate(self, vertex_values: NDArray[np.float64], faces: NDArray[np.int64]) -> NDArray[np.float64]:
        """Interpolate per-vertex values (V, C) to pixels: (H, W, C), zeros where nothing is hit."""
        H, W = self.face.shape
        out = np.zeros((H, W, vertex_values.shape[1]), dtype=np.float64)
        hit = self.face >= 0
        tri = faces[self.face[hit]]  # (n, 3)
        b = self.bary[hit]  # (n, 3)
        out[hit] = np.einsum("nk,nkc->nc", b, vertex_values[tri])
        return out


def rasterize(vertices: NDArray[np.float64], faces: NDArray[np.int64], camera: Camera, near: float = 1e-3) -> Raster:
    """Rasterise a mesh seen by ``camera``.

    Args:
        vertices: (V, 3) world coordinates.
        faces: (F, 3) vertex indices.
        camera: OpenCV pinhole camera; its width and height set the image size.
        near: triangles with a vertex at camera z < near are dropped.

    Returns:
        :class:`Raster` with depth (H, W), face (H, W) and barycentrics (H, W, 3).
    """
    H, W = camera.height, camera.width
    depth = np.full(H * W, np.inf)
    face_buf = np.full(H * W, -1, dtype=np.int64)
    bary_buf = np.zeros((H * W, 3))
    faces = np.asarray(faces, dtype=np.int64)
    if len(faces) == 0:
        return Raster(depth.reshape(H, W), face_buf.reshape(H, W), bary_buf.reshape(H, W, 3))

    z, uv = _project(vertices, camera)
    tris = _setup_triangles(uv, z, faces, near, H, W)
    for lo, hi in itertools.pairwise(_chunk_bounds(tris.counts)):
        if hi <= lo:
            continue
        covered = _covered_pixels(tris, lo, hi)
        if covered is None:
            continue
        _depth_test(tris, covered, W, depth, face_buf, bary_buf)

    return Raster(depth.reshape(H, W), face_buf.reshape(H, W), bary_buf.reshape(H, W, 3))


@dataclass(frozen=True)
class _Triangles:
    """Screen-space set-up of the triangles kept by :func:`rasterize` (F' kept, n of them with pixels).

    Attributes:
        fidx: (F',) int64 index of each kept triangle in the mesh's faces.
        tri_z: (F', 3) float64 camera-frame z of its vertices.
        a, b, c: (F', 2) float64 pixel coordinates (u, v) of its vertices.
        area: (F',) float64 twice its signed screen area, in square pixels.
        x0, y0: (F',) int64 first column and row of its clipped pixel bounding box.
        bw: (F',) int64 width of that box in pixels (0 when empty).
        sel: (n,) int64 indices (into the kept triangles) of those with a non-degenerate area and a
            non-empty box.
        counts: (n,) int64 pixels in the box of each selected triangle.
    """

    fidx: NDArray[np.int64]
    tri_z: NDArray[np.float64]
    a: NDArray[np.float64]
    b: NDArray[np.float64]
    c: NDArray[np.float64]
    area: NDArray[np.float64]
    x0: NDArray[np.int64]
    y0: NDArray[np.int64]
    bw: NDArray[np.int64]
    sel: NDArray[np.int64]
    counts: NDArray[np.int64]


@dataclass(frozen=True)
class _Covered:
    """Pixel candidates of one chunk that lie inside their triangle (m of them).

    Attributes:
        t: (m,) int64 index of the triangle (into the kept triangles) covering the pixel.
        px, py: (m,) int64 column and row of the pixel.
        weights: (m, 3) float64 screen-space barycentric weights of the pixel centre.
    """

    t: NDArray[np.int64]
    px: NDArray[np.int64]
    py: NDArray[np.int64]
    weights: NDArray[np.float64]


def _project(vertices: NDArray[np.float64], camera: Camera) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Camera-frame depth z (V,) and pixel coordinates uv (V, 2) of world ``vertices`` (V, 3)."""
    cam = camera.to_camera(np.asarray(vertices, dtype=np.float64))
    z = cam[:, 2]
    uv = (cam @ camera.K.T)[:, :2] / np.where(np.abs(z) < 1e-12, 1e-12, z)[:, None]
    return z, uv


def _setup_triangles(
    uv: NDArray[np.float64], z: NDArray[np.float64], faces: NDArray[np.int64], near: float, H: int, W: int
) -> _Triangles:
    """Drop triangles nearer than ``near``; compute screen areas, clipped (H, W) pixel boxes and their sizes."""
    keep = np.all(z[faces] >= near, axis=1)
    fidx = np.nonzero(keep)[0]
    tri_uv = uv[faces[fidx]]  # (F', 3, 2)
    tri_z = z[faces[fidx]]  # (F', 3)
    a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
    area = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    x0 = np.clip(np.ceil(tri_uv[..., 0].min(1)), 0, W).astype(np.int64)
    x1 = np.clip(np.floor(tri_uv[..., 0].max(1)), -1, W - 1).astype(np.int64)
    y0 = np.clip(np.ceil(tri_uv[..., 1].min(1)), 0, H).astype(np.int64)
    y1 = np.clip(np.floor(tri_uv[..., 1].max(1)), -1, H - 1).astype(np.int64)
    bw = np.maximum(x1 - x0 + 1, 0)
    bh = np.maximum(y1 - y0 + 1, 0)
    valid = (np.abs(area) > 1e-12) & (bw > 0) & (bh > 0)
    sel = np.nonzero(valid)[0]
    counts = bw[sel] * bh[sel]
    return _Triangles(fidx, tri_z, a, b, c, area, x0, y0, bw, sel, counts)


def _chunk_bounds(counts: NDArray[np.int64]) -> list[int]:
    """Split the candidate list into chunks of at most _CHUNK entries (a huge triangle stays whole).

    Returns the boundaries, indices into ``counts`` (n,): chunk k holds triangles ``bounds[k]:bounds[k + 1]``.
    """
    starts = np.concatenate([[0], np.cumsum(counts)])
    chunk_bounds = [0]
    limit = _CHUNK
    for i in range(1, len(starts)):
        if starts[i] > limit and i - 1 > chunk_bounds[-1]:
            chunk_bounds.append(i - 1)
            limit = starts[i - 1] + _CHUNK
    chunk_bounds.append(len(counts))
    return chunk_bounds


def _covered_pixels(tris: _Triangles, lo: int, hi: int) -> _Covered | None:
    """The box pixels of selected triangles ``lo:hi`` whose centres lie inside them; None when there are none."""
    s = tris.sel[lo:hi]
    cnt = tris.counts[lo:hi]
    owner = np.repeat(np.arange(len(s)), cnt)
    local = np.arange(int(cnt.sum())) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    t = s[owner]
    px = tris.x0[t] + local % tris.bw[t]
    py = tris.y0[t] + local // tris.bw[t]
    pa, pb, pc = tris.a[t], tris.b[t], tris.c[t]
    ar = tris.area[t]
    # Barycentric weights from signed sub-areas (screen space).
    l0 = ((pb[:, 0] - px) * (pc[:, 1] - py) - (pb[:, 1] - py) * (pc[:, 0] - px)) / ar
    l1 = ((pc[:, 0] - px) * (pa[:, 1] - py) - (pc[:, 1] - py) * (pa[:, 0] - px)) / ar
    l2 = 1.0 - l0 - l1
    inside = (l0 >= -1e-9) & (l1 >= -1e-9) & (l2 >= -1e-9)
    if not np.any(inside):
        return None
    l = np.stack([l0, l1, l2], axis=1)[inside]
    return _Covered(t[inside], px[inside], py[inside], l)


def _depth_test(
    tris: _Triangles,
    covered: _Covered,
    W: int,
    depth: NDArray[np.float64],
    face_buf: NDArray[np.int64],
    bary_buf: NDArray[np.float64],
) -> None:
    """Write the nearest covered fragment of each pixel into the flat buffers (H*W,) and (H*W, 3) where it
    is nearer than what they hold (perspective-correct depth and barycentrics)."""
    t, px, py, l = covered.t, covered.px, covered.py, covered.weights
    inv = l / tris.tri_z[t]  # perspective-correct: interpolate 1/z linearly in screen space
    inv_z = inv.sum(1)
    d = 1.0 / inv_z
    bc = inv / inv_z[:, None]
    pid = py * W + px
    order = np.lexsort((d, pid))
    pid_sorted = pid[order]
    first = order[np.concatenate([[True], pid_sorted[1:] != pid_sorted[:-1]])]
    win_pid = pid[first]
    better = d[first] < depth[win_pid]
    w = first[better]
    depth[pid[w]] = d[w]
    face_buf[pid[w]] = tris.fidx[t[w]]
    bary_buf[pid[w]] = bc[w]
