"""Does a mirror-symmetry prior make the silhouettes single out the cameras? (issue 16, a diagnosis)

``coherence_anneal.py`` (the sibling profile) finds that, with the TRUE translations, simulated annealing of
the silhouette coherence over the rotations reaches the true cameras' coherence with cameras 49-73 degrees
off in 9 of 12 clusters: ten silhouettes admit wrong camera sets. Every family of the synthetic world (and
most made objects) is symmetric about a vertical plane. If the object is, each view ``(R, t, K)`` with its
mask gives a second, virtual view of the same object: the camera ``(F R M, F t)`` with ``cx`` mirrored and
the mask flipped left to right, where ``M = I - 2 n n^T`` reflects the world about the plane through the
origin with horizontal normal ``n`` and ``F = diag(-1, 1, 1)``. (Proof: for a point ``X = M Y`` of the
object, ``F (R X + t) = (F R M) Y + F t``, so the virtual camera sees ``Y`` where the real one sees ``X``,
at ``u' = 2 c_x - u``.) The coherence of the 2F views is annealed as ``coherence_anneal.py`` anneals the F
(same steps, temperatures and random starts at the true translations; one more unknown, the plane's
azimuth, proposed with probability 0.1 by a normal step of 10 degrees or drawn anew), without the final grid
ascent. The truth is scored with its best plane (36 azimuths). Rotation errors are against the truth and
against its mirror set (the virtual cameras of the truth under its best plane, which explain the same
pairs of views), the smaller kept. Worlds 601 and 602 at 96 px, the true clusters, the world's masks,
tolerance 3 % of the silhouettes' size; one torch thread, the two worlds in two processes. Nothing is
chosen here.
Writes ``benchmarks/profiles/mirror-anneal.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/mirror_anneal.py``.
"""

import json
import multiprocessing as mp
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from coherence_anneal import STEPS, TEMPERATURE, true_clusters, turned
from silhouette_search import SEARCH_RESOLUTION, random_start, rotation_error

from miner_core.bench.common import machine_info
from miner_core.geometry.cameras import Camera
from miner_core.geometry.upright import estimate_up, upright_rotation
from miner_core.recon.coherence import SilhouetteCoherence, carving_tolerance_px

SEEDS = (601, 602)
SIZE = 96
PLANE_STEP = 0.1


def plane_normal(u: np.ndarray, phi: float) -> np.ndarray:
    """The horizontal unit normal at azimuth ``phi`` (radians) about the up direction ``u``."""
    a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    return np.cos(phi) * a + np.sin(phi) * np.cross(u, a)


def mirrored(c: Camera, n: np.ndarray) -> Camera:
    """The virtual camera of the module docstring: ``c`` mirrored about the plane through the origin, normal ``n``."""
    F = np.diag([-1.0, 1.0, 1.0])
    M = np.eye(3) - 2 * np.outer(n, n)
    K = c.K.copy()
    K[0, 2] = c.width - 1 - K[0, 2]
    return Camera(R=F @ c.R @ M, t=F @ c.t, K=K, width=c.width, height=c.height)


class MirrorCoherence:
    """Silhouette coherence of F cameras and their F mirror views about a vertical plane of azimuth ``phi``."""

    def __init__(self, masks: list[np.ndarray], cams: list[Camera], u: np.ndarray, phi: float, tol: int,
                 resolution: int) -> None:  # fmt: skip
        self.F, self.u, self.phi = len(cams), u, phi
        n = plane_normal(u, phi)
        self.coh = SilhouetteCoherence([*masks, *(m[:, ::-1] for m in masks)], [*cams, *(mirrored(c, n) for c in cams)],
                                       resolution=resolution, tolerance_px=tol)  # fmt: skip
        self.views = list(self.coh._views)

    def score(self, views: list[Any] | None = None) -> float:
        return float(self.coh._score(views if views is not None else self.views).mean())

    def with_view(self, k: int, cam: Camera) -> list[Any]:
        views = list(self.views)
        views[k] = self.coh.project(k, cam)
        views[self.F + k] = self.coh.project(self.F + k, mirrored(cam, plane_normal(self.u, self.phi)))
        return views

    def with_plane(self, phi: float) -> list[Any]:
        n = plane_normal(self.u, phi)
        return self.views[: self.F] + [self.coh.project(self.F + k, mirrored(self.coh.cameras[k], n))
                                       for k in range(self.F)]  # fmt: skip

    def commit(
        self, views: list[Any], k: int | None = None, cam: Camera | None = None, phi: float | None = None
    ) -> None:
        self.views = views
        if cam is not None and k is not None:
            self.coh.cameras[k] = cam
        if phi is not None:
            self.phi = phi


def anneal(
    masks: list[np.ndarray], start: list[Camera], tol: int, rng: np.random.Generator
) -> tuple[list[Camera], float]:
    """The annealing of the module docstring from ``start`` (translations kept); the best set seen and its plane."""
    u = estimate_up(np.stack([c.R for c in start]))
    mc = MirrorCoherence(masks, start, u, float(rng.uniform(0, np.pi)), tol, SEARCH_RESOLUTION)
    dirs = [c.R[2].copy() for c in start]
    score = mc.score()
    best = (score, list(mc.coh.cameras[: mc.F]), mc.phi)
    for i in range(STEPS):
        T = TEMPERATURE[0] * (TEMPERATURE[1] / TEMPERATURE[0]) ** (i / STEPS)
        k, cam, phi, d = None, None, None, None
        if rng.random() < PLANE_STEP:
            phi = float(rng.uniform(0, np.pi)) if rng.random() < 0.2 else mc.phi + float(rng.normal()) * np.radians(10)
            views = mc.with_plane(phi)
        else:
            k = int(rng.integers(mc.F))
            d = turned(rng.normal(size=3), u, 180.0, rng) if rng.random() < 0.2 else turned(dirs[k], u, 15.0, rng)
            c = mc.coh.cameras[k]
            cam = Camera(R=upright_rotation(d, u), t=c.t, K=c.K, width=c.width, height=c.height)
            views = mc.with_view(k, cam)
        s = mc.score(views)
        if s >= score or rng.random() < np.exp((s - score) / T):
            mc.commit(views, k, cam, phi)
            if k is not None and d is not None:
                dirs[k] = d
            score = s
            if s > best[0]:
                best = (s, list(mc.coh.cameras[: mc.F]), mc.phi)
    return best[1], best[2]


def world_rows(seed: int) -> list[dict[str, Any]]:
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    rows = []
    for inst, truth, masks in true_clusters(seed, SIZE):
        t0 = time.perf_counter()
        tol = carving_tolerance_px(masks, 0.03)
        u = estimate_up(np.stack([c.R for c in truth]))

        def mirror_score(cams: list[Camera], phi: float, masks: Any = masks, tol: int = tol, u: Any = u) -> float:
            return round(MirrorCoherence(masks, cams, u, phi, tol, 48).score(), 4)

        truth_phi = max(np.linspace(0, np.pi, 36, endpoint=False), key=lambda p: mirror_score(truth, float(p)))
        mirror_truth = [mirrored(c, plane_normal(u, float(truth_phi))) for c in truth]
        found, phi = anneal(masks, random_start(truth, rng), tol, rng)
        row: dict[str, Any] = {
            "seed": seed, "instance": inst.id, "family": inst.family, "views": len(truth), "px": tol,
            "truth": [mirror_score(truth, float(truth_phi)),
                      SilhouetteCoherence(masks, truth, tolerance_px=tol).score()],
            "found": [mirror_score(found, phi), SilhouetteCoherence(masks, found, tolerance_px=tol).score()],
            "found_error_deg": min(rotation_error(found, truth), rotation_error(found, mirror_truth)),
            "seconds": round(time.perf_counter() - t0, 1),
        }  # fmt: skip
        print(row, flush=True)
        rows.append(row)
    return rows


def main() -> None:
    t0 = time.perf_counter()
    with mp.get_context("spawn").Pool(len(SEEDS)) as pool:
        rows = [r for rs in pool.map(world_rows, SEEDS) for r in rs]
    gap = [r["truth"][0] - r["found"][0] for r in rows]
    summary = {
        "found_within_0.01_of_truth_or_above": sum(g <= 0.01 for g in gap),
        "of_those_over_30_deg_off": sum(
            g <= 0.01 and r["found_error_deg"] > 30 for g, r in zip(gap, rows, strict=True)
        ),
        "truth_minus_found_median": round(float(np.median(gap)), 4),
        "found_rotation_error_median_deg": float(np.median([r["found_error_deg"] for r in rows])),
        "found_within_15_deg": sum(r["found_error_deg"] <= 15 for r in rows),
    }
    info = machine_info()
    out = {"machine": info, "wall_seconds": round(time.perf_counter() - t0, 1), "steps": STEPS, "summary": summary,
           "rows": rows}  # fmt: skip
    Path("benchmarks/profiles/mirror-anneal.json").write_text(json.dumps(out, indent=1))
    lines = ["# Annealing the silhouette coherence with a mirror-symmetry prior (issue 16)", "",
             f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, one thread "
             "per world. Command: `OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/mirror_anneal.py` "
             f"(method in its docstring; worlds {SEEDS[0]} and {SEEDS[1]} at {SIZE} px, {STEPS} proposals; "
             f"{out['wall_seconds'] / 60:.0f} minutes).", "",
             "Coherence with the mirror views (and without them, the 48^3 coherence of the pose search) of the truth "
             "and of the set the annealing found; its median rotation error.", "",
             "| world | cluster | px | truth | found | found: error (deg) |",
             "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        lines.append(f"| {r['seed']} | {r['instance']} {r['family']} | {r['px']} | {r['truth'][0]:.3f} "
                     f"({r['truth'][1]:.3f}) | {r['found'][0]:.3f} ({r['found'][1]:.3f}) | "
                     f"{r['found_error_deg']:.0f} |")  # fmt: skip
    lines += ["", "Summary: " + ", ".join(f"{a.replace('_', ' ')} {b}" for a, b in summary.items())]
    Path("benchmarks/profiles/mirror-anneal.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
