"""Do the colours single out the cameras where the silhouettes do not? A photo-consistency probe (issue 16)

``coherence_anneal.py`` finds camera sets 30-70 degrees off that explain a cluster's silhouettes as well as
the true cameras. The silhouettes ignore the pixels inside them. Where every view of a cluster shows one
texture (the world's ``per-instance`` instances; a real object photographed from around), a surface point
has one albedo in every view that sees it, so under the right cameras the colours the views give each point
of the carved hull agree, and under wrong ones they do not. Point matchers (SIFT, dense DINOv2) failed on
these renders (repeating procedural patterns, low resolution: ``point-sources-synth.md``); a score over the
whole surface needs no matches.

The score of a camera set: the visual hull of the world's masks at 48^3 (:class:`SilhouetteCoherence`, the
pose search's 3 % carving tolerance); its surface voxels (occupied with an empty 6-neighbour); in each view
the voxels whose depth is within 1.5 voxels of a 5 x 5 min-filtered z-buffer of the surface voxels'
centres (visible), at a pixel inside the mask eroded by 1 px; each such view's chromaticity there
(r, g) / (r + g + b), which the world's white Lambert light does not change; per voxel seen by at least 3
views the root-mean-square deviation of its chromaticities from their mean; the score is the median over
the voxels (lower: more consistent), and the share of surface voxels it covers.

Camera sets per true cluster of worlds 601 and 602 (96 px, the ladder's configuration, not its seeds): the
truth; the truth with every rotation turned by a random axis-angle of 10, 20 and 40 degrees (translations
kept); and the silhouette anneal of ``coherence_anneal.py`` from a random level start (true translations),
which reaches the truth's coherence far from the truth. Nothing is chosen here.
Writes ``benchmarks/profiles/photo-consistency.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_consistency.py``.
"""

import json
import multiprocessing as mp
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
from coherence_anneal import anneal
from scipy.spatial.transform import Rotation
from silhouette_search import grid_ascent, random_start, rotation_error

from miner_core.bench.common import machine_info
from miner_core.bench.ladder import ladder_world
from miner_core.geometry.cameras import Camera
from miner_core.io.images import read_mask, read_rgb
from miner_core.recon.coherence import SilhouetteCoherence, carving_tolerance_px

SEEDS = (601, 602)
SIZE = 96
RESOLUTION = 48
MIN_VIEWS = 3
TURNS_DEG = (10.0, 20.0, 40.0)


def surface_voxels(coh: SilhouetteCoherence) -> np.ndarray:
    """(S,) indices of the hull's voxels with an empty 6-neighbour (the grid's border counts as empty)."""
    n = round(len(coh.points) ** (1 / 3))
    occ = coh._kept([v.keep for v in coh._views]).reshape(n, n, n)
    pad = np.pad(occ, 1)
    inner = np.ones_like(occ)
    for ax in range(3):
        for s in (-1, 1):
            inner &= np.roll(pad, s, axis=ax)[1:-1, 1:-1, 1:-1]
    return np.flatnonzero((occ & ~inner).reshape(-1))


def chromaticity(img: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 -> (H, W, 2) float (r, g) / (r + g + b)."""
    f = img.astype(np.float64) + 1.0
    return f[..., :2] / f.sum(axis=2, keepdims=True)


def surface_samples(images: list[np.ndarray], masks: list[np.ndarray], cams: list[Camera], tol: int) -> np.ndarray:
    """(F, S, 2) the chromaticity each view gives each surface voxel of the hull of ``cams`` (NaN: not seen)."""
    coh = SilhouetteCoherence(masks, cams, resolution=RESOLUTION, tolerance_px=tol)
    surf = surface_voxels(coh)
    X = coh.points[surf]
    samples = np.full((len(cams), len(surf), 2), np.nan)
    for k, (img, m, c) in enumerate(zip(images, masks, cams, strict=True)):
        x = X @ c.R.T + c.t
        z = x[:, 2]
        u = np.rint(x[:, 0] / z * c.K[0, 0] + c.K[0, 2]).astype(int)
        v = np.rint(x[:, 1] / z * c.K[1, 1] + c.K[1, 2]).astype(int)
        H, W = m.shape
        ok = (z > 0) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        zbuf = np.full((H, W), np.inf, np.float32)
        np.minimum.at(zbuf, (v[ok], u[ok]), z[ok].astype(np.float32))
        zbuf = cv2.erode(zbuf, np.ones((5, 5), np.uint8))
        inner = cv2.erode(m.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        vis = ok.copy()
        vis[ok] = (z[ok] <= zbuf[v[ok], u[ok]] + 1.5 * coh.voxel) & inner[v[ok], u[ok]]
        samples[k, vis] = chromaticity(img)[v[vis], u[vis]]
    return samples


def photo_score(images: list[np.ndarray], masks: list[np.ndarray], cams: list[Camera], tol: int) -> dict[str, float]:
    """The module docstring's score of ``cams``: median per-voxel chromaticity deviation and coverage."""
    samples = surface_samples(images, masks, cams, tol)
    seen = np.isfinite(samples[..., 0]).sum(0)
    use = seen >= MIN_VIEWS
    if not use.any():
        return {"median_dev": float("nan"), "coverage": 0.0}
    s = samples[:, use]
    dev = np.sqrt(np.nanmean(((s - np.nanmean(s, axis=0)) ** 2).sum(-1), axis=0))
    return {"median_dev": round(float(np.median(dev)), 5), "coverage": round(float(use.mean()), 3)}


def turned(cams: list[Camera], deg: float, rng: np.random.Generator) -> list[Camera]:
    """Each camera's rotation turned by ``deg`` about a random axis (the translation kept)."""
    out = []
    for c in cams:
        a = rng.normal(size=3)
        dR = Rotation.from_rotvec(a / np.linalg.norm(a) * np.radians(deg)).as_matrix()
        out.append(Camera(R=dR @ c.R, t=c.t, K=c.K, width=c.width, height=c.height))
    return out


def true_clusters(seed: int, size: int) -> Iterator[tuple[Any, list[Camera], list[np.ndarray], list[np.ndarray]]]:
    """Each true cluster of the ladder-configured world ``seed``: instance, true cameras, masks and images."""
    with tempfile.TemporaryDirectory() as tmp_name:
        scene = ladder_world(Path(tmp_name) / "w", seed, size)
        for inst in scene.truth.instances:
            ims = scene.images_of(inst.id)
            masks = [read_mask(scene.root / "masks" / f"{Path(i.file).stem}.png") for i in ims]
            yield inst, [scene.camera(i) for i in ims], masks, [read_rgb(scene.root / i.file) for i in ims]


def per_instance_clusters(
    seed: int,
) -> Iterator[tuple[Any, list[Camera], list[np.ndarray], list[np.ndarray], int]]:
    """:func:`true_clusters` of world ``seed`` at :data:`SIZE` whose views all show one texture (per-instance),
    each with its carving tolerance (the pose search's 3 %)."""
    for inst, truth, masks, images in true_clusters(seed, SIZE):
        if inst.texture_mode == "per-instance":
            yield inst, truth, masks, images, carving_tolerance_px(masks, 0.03)


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    rng = np.random.default_rng(seed)
    rows = []
    for inst, truth, masks, images in true_clusters(seed, SIZE):
        t0 = time.perf_counter()
        tol = carving_tolerance_px(masks, 0.03)
        row: dict[str, Any] = {
            "seed": seed,
            "instance": inst.id,
            "family": inst.family,
            "texture": inst.texture_mode,
            "views": len(truth),
            "truth": photo_score(images, masks, truth, tol),
        }
        for deg in TURNS_DEG:
            row[f"turned {deg:.0f}"] = photo_score(images, masks, turned(truth, deg, rng), tol)
        found = grid_ascent(masks, anneal(masks, random_start(truth, rng), tol, rng), tol)
        row["anneal"] = {
            **photo_score(images, masks, found, tol),
            "rotation_error_deg": rotation_error(found, truth),
            "coherence": round(SilhouetteCoherence(masks, found, tolerance_px=tol).score(), 4),
            "truth_coherence": round(SilhouetteCoherence(masks, truth, tolerance_px=tol).score(), 4),
        }
        row["seconds"] = round(time.perf_counter() - t0, 1)
        print(row, flush=True)
        rows.append(row)
    return rows


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out = {}
    for mode in sorted({r["texture"] for r in rows}):
        rs = [r for r in rows if r["texture"] == mode]
        out[mode] = (
            {"clusters": len(rs)}
            | {
                f"truth_below_{k.replace(' ', '_')}": sum(r["truth"]["median_dev"] < r[k]["median_dev"] for r in rs)
                for k in [f"turned {d:.0f}" for d in TURNS_DEG] + ["anneal"]
            }
            | {
                "median_ratio_anneal_to_truth": round(
                    float(np.median([r["anneal"]["median_dev"] / r["truth"]["median_dev"] for r in rs])), 3
                )
            }
        )
    return out


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(SEEDS)) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    summary = summarise(rows)
    info = machine_info()
    out = {"machine": info, "wall_seconds": round(time.perf_counter() - t0, 1), "summary": summary, "rows": rows}
    Path("benchmarks/profiles/photo-consistency.json").write_text(json.dumps(out, indent=1))
    keys = ["truth"] + [f"turned {d:.0f}" for d in TURNS_DEG] + ["anneal"]
    lines = [
        "# Photo-consistency of the carved hull under true, turned and annealed cameras (issue 16)",
        "",
        f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, one "
        "process per world. Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/photo_consistency.py` "
        f"(method in its docstring; worlds {SEEDS[0]} and {SEEDS[1]} at {SIZE} px; "
        f"{out['wall_seconds'] / 60:.0f} minutes).",
        "",
        "Each cell: the median chromaticity deviation of the hull's surface voxels over the views that see "
        "them (lower: the views agree), and in brackets the share of the surface seen by 3 views or more. "
        "The anneal's cell adds its median rotation error and its silhouette coherence against the truth's.",
        "",
        "| world | cluster | texture | " + " | ".join(keys) + " |",
        "| --- | --- | --- | " + " | ".join("---" for _ in keys) + " |",
    ]
    for r in rows:
        cells = [f"{r[k]['median_dev']:.4f} ({r[k]['coverage']:.2f})" for k in keys]
        a = r["anneal"]
        cells[-1] += f"; {a['rotation_error_deg']:.0f} deg, {a['coherence']:.3f} vs {a['truth_coherence']:.3f}"
        lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | {r['texture']} | " + " | ".join(cells) + " |")
    lines += ["", "Summary (per texture mode: clusters where the truth's deviation is below each set's):", ""]
    lines += [f"* {m}: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in s.items()) for m, s in summary.items()]
    Path("benchmarks/profiles/photo-consistency.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
