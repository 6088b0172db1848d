"""Profile (issues 15 (c) and 16): how far from the true cameras the bundle adjustment can start and still come
back. Each view's true camera is turned by ``angle`` degrees about a random axis through the object's centre
(seeded per view), the silhouettes are bundle-adjusted (``reconstruct``, the defaults unless overridden), and
the median rotation error after alignment and F1@0.05 are measured. See ``camera-basin.md`` beside this file.

Run: ``python benchmarks/profiles/camera_basin.py dino 15 30 45 60`` (middlebury-dino, F1 against the visual
hull of the true cameras) or ``python benchmarks/profiles/camera_basin.py SEED ANGLE [CONFIG ...]`` (the first
four instances with five or more parts of the geometry world SEED, F1 against the true meshes; each CONFIG
``defaults`` or ``ReconConfig`` fields, e.g. ``lr_rotation=2e-2,lr_translation=2e-2``).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from miner_core.geometry.cameras import Camera
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct


def parse_config(text: str) -> dict[str, float]:
    """``"lr_rotation=2e-2,lr_translation=2e-2"`` -> ``{"lr_rotation": 0.02, ...}``; ``"defaults"`` -> ``{}``."""
    if text == "defaults":
        return {}
    return {k: float(v) for k, v in (item.split("=") for item in text.split(","))}


def turned(cams: list[Camera], centre: np.ndarray, angle_deg: float, rng: np.random.Generator) -> list[Camera]:
    """Each camera turned by ``angle_deg`` about a random axis through ``centre``: ``x_cam = R (Q (x - c) + c) + t``."""
    out = []
    for k in cams:
        axis = rng.normal(size=3)
        Q = Rotation.from_rotvec(np.radians(angle_deg) * axis / np.linalg.norm(axis)).as_matrix()
        R = k.R @ Q
        out.append(Camera(R=R, t=k.t + k.R @ centre - R @ centre, K=k.K, width=k.width, height=k.height))
    return out


def dino(angles: list[float]) -> None:
    from miner_core.bench.real import _f1, dino_set, load_cameras, reference_hull
    from miner_core.io.images import read_mask

    d = dino_set()
    stems, cams = load_cameras(d / "cameras.json", d / "images")
    masks = [read_mask(d / "masks" / f"{s}.png") for s in stems]
    hull = reference_hull(masks, cams)
    centre = np.asarray(hull.bounds).mean(0)
    truth = np.stack([k.R for k in cams])
    for angle in angles:
        start = turned(cams, centre, angle, np.random.default_rng(0))
        t0 = time.perf_counter()
        res = reconstruct(masks, start, ReconConfig(device="cpu"))
        e0 = rotation_errors(np.stack([s.R for s in start]), truth).median_deg
        e1 = rotation_errors(np.stack([s.R for s in res.cameras]), truth)
        f1 = _f1(extract_mesh(res.field, masks, res.cameras).mesh, hull, align=True)["f1"]
        print(f"| {angle:.0f} | {e0:.1f} | {e1.median_deg:.1f} | {np.percentile(e1.errors_deg, 75):.1f} | "
              f"{f1:.3f} | {time.perf_counter() - t0:.0f} |", flush=True)  # fmt: skip


def synthetic(seed: int, angle: float, configs: list[dict]) -> None:
    from miner_core.bench.common import geometry_instances, geometry_world
    from miner_core.io.images import read_mask
    from miner_core.io.meshes import load_mesh
    from miner_core.metrics.shape import evaluate_shape

    scene = geometry_world(Path(tempfile.mkdtemp()) / "w", seed=seed)
    insts = geometry_instances(scene, 4)
    for kw in configs:
        errs, f1s = [], []
        for inst in insts:
            ims = scene.images_of(inst.id)
            masks = [read_mask(scene.path(i.mask)) for i in ims]
            cams = [scene.camera(i) for i in ims]
            gt = load_mesh(scene.path(inst.mesh))
            start = turned(cams, np.asarray(gt.vertices).mean(0), angle, np.random.default_rng(inst.id))
            res = reconstruct(masks, start, ReconConfig(device="cpu", **kw))
            errs.append(rotation_errors(np.stack([s.R for s in res.cameras]), np.stack([k.R for k in cams])).median_deg)
            f1s.append(float(evaluate_shape(extract_mesh(res.field, masks, res.cameras).mesh, gt, align=True).f1))
        print(f"| {seed} | {angle:.0f} | {kw or 'defaults'} | {np.mean(errs):.1f} | {np.mean(f1s):.3f} "
              f"({', '.join(f'{f:.3f}' for f in f1s)}) |", flush=True)  # fmt: skip


if __name__ == "__main__":
    torch.set_num_threads(2)
    if sys.argv[1] == "dino":
        print("| turned by (deg) | start median (deg) | after median (deg) | after p75 (deg) | F1 vs hull | seconds |")
        print("| --- | --- | --- | --- | --- | --- |")
        dino([float(a) for a in sys.argv[2:]])
    else:
        print("| world | turned by (deg) | settings | rotation error after, mean of medians (deg) | F1 (each) |")
        print("| --- | --- | --- | --- | --- |")
        synthetic(int(sys.argv[1]), float(sys.argv[2]), [parse_config(a) for a in sys.argv[3:]] or [{}])
