"""Pictures people would rather see than read: contact sheets of worlds and reconstructions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image

from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.render.shading import render_gray


def showcase_camera(size: int, azimuth_deg: float = 35.0, elevation_deg: float = 25.0) -> Camera:
    """A fixed camera looking at the origin, framing a unit-size object (OpenCV, world y up)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    eye = 2.4 * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    R, t = look_at(eye, np.zeros(3))
    return Camera(R=R, t=t, K=intrinsics(size * 1.2, size, size), width=size, height=size)


def render_mesh_views(mesh: trimesh.Trimesh, size: int, azimuths: tuple[float, ...] = (35.0,)) -> NDArray[np.uint8]:
    """(size, size * len(azimuths), 3) grey renders of ``mesh`` from the showcase cameras."""
    V, F = np.asarray(mesh.vertices, np.float64), np.asarray(mesh.faces, np.int64)
    return np.concatenate([render_gray(V, F, showcase_camera(size, az)) for az in azimuths], axis=1)


def label(tile: NDArray[np.uint8], text: str) -> NDArray[np.uint8]:
    """A copy of ``tile`` with ``text`` in its top-left corner on a dark band."""
    out = np.ascontiguousarray(tile.copy())
    h = max(12, tile.shape[0] // 9)
    out[:h] = (out[:h] * 0.35).astype(np.uint8)
    cv2.putText(out, text, (3, h - 3), cv2.FONT_HERSHEY_SIMPLEX, h / 30, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def part_colors(parts: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """(H, W, 3) false colours of a part-id image (0 = black)."""
    p = parts.astype(np.int64)
    rgb = np.stack([(p * 53) % 256, (p * 97) % 256, (p * 151) % 256], axis=-1)
    rgb[p == 0] = 0
    return rgb.astype(np.uint8)


def save_grid(rows: list[list[NDArray[np.uint8]]], path: str | Path, pad: int = 2) -> Path:
    """Write rows of equal-height RGB tiles as one PNG (rows padded to the widest)."""
    strips = []
    for row in rows:
        h = max(t.shape[0] for t in row)
        tiles = []
        for t in row:
            if t.ndim == 2:
                t = np.repeat(t[..., None], 3, axis=2)
            tiles.append(np.pad(t, ((0, h - t.shape[0]), (pad, pad), (0, 0)), constant_values=255))
        strips.append(np.concatenate(tiles, axis=1))
    w = max(s.shape[1] for s in strips)
    strips = [np.pad(s, ((pad, pad), (0, w - s.shape[1]), (0, 0)), constant_values=255) for s in strips]
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.concatenate(strips, axis=0)).save(p)
    return p


def turntable_pngs(mesh: trimesh.Trimesh, size: int = 128, frames: int = 4) -> list[bytes]:
    """PNG bytes of ``frames`` grey renders of ``mesh`` (normalised to unit size, centred) at evenly spaced
    azimuths, rendered on the CPU: the catalogue's thumbnails."""
    m = mesh.copy()
    lo, hi = m.bounds
    m.apply_translation(-(lo + hi) / 2.0)
    m.apply_scale(1.0 / max(float(np.max(hi - lo)), 1e-12))
    out = []
    for k in range(frames):
        img = render_mesh_views(m, size, (35.0 + 360.0 * k / frames,))
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if not ok:
            raise RuntimeError("PNG encoding failed")
        out.append(buf.tobytes())
    return out


def plot_error_vs_f1(
    errors: list[float],
    f1s: list[float],
    path: str | Path,
    thresholds: dict[str, float] | None = None,
    good_f1: float = 0.5,
    title: str = "reprojection error against F1 (each point a mined shape)",
) -> Path:
    """The paper's filtering figure: a scatter of each shape's converged reprojection loss against its F1
    to the truth, with vertical lines at the named acceptance ``thresholds`` and a horizontal one at
    ``good_f1``. Written as PNG (matplotlib, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4), dpi=120)
    ax.scatter(errors, f1s, s=18, c=["tab:green" if f >= good_f1 else "tab:red" for f in f1s], alpha=0.8)
    ax.axhline(good_f1, color="grey", lw=0.8, ls=":")
    for (name, t), style in zip((thresholds or {}).items(), ("-", "--", "-.", ":"), strict=False):
        ax.axvline(t, color="black", lw=1, ls=style, label=f"{name} = {t:.3g}")
    ax.set_xlabel("converged reprojection loss")
    ax.set_ylabel("F1@0.05 against the true mesh")
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=9)
    if thresholds:
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
