"""Helpers shared by the benchmark suites: the machine a figure ran on, peak memory, the geometry
bench's world and its per-instance start (used by the geometry and speed suites)."""

from __future__ import annotations

import os
import platform
import resource
from pathlib import Path
from typing import Any

import numpy as np

from miner_core import __version__
from miner_core.errors import ShapeMinerError
from miner_core.io.meshes import load_mesh
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world


def machine_info() -> dict[str, Any]:
    """The machine a benchmark ran on: CPU model and count, memory, Python, numpy, torch, GPU if any."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = None
    try:
        mem_gib = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        pass
    info: dict[str, Any] = {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "memory_gib": mem_gib,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "shapeminer": __version__,
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        info["torch"] = None
    return info


def write_profile(stem: str, res: dict[str, Any], title: str, method: str, body: list[str],
                  command: str | None = None) -> Path:
    """Write a profile's ``benchmarks/profiles/<stem>.json`` (``res``, with ``machine`` and ``seconds``) and its
    ``.md``: ``title``, a line with the date, the machine, the wall time, the command and ``method`` (how to
    read it), then ``body``; returns the Markdown's path (relative to the working directory, the repo root).
    ``command`` replaces the one read from ``stem`` (``.venv/bin/python benchmarks/profiles/<stem>.py``) where
    a variant chose its run by environment and ``stem`` carries a suffix the script's name does not."""
    import json
    import time

    out = Path("benchmarks/profiles")
    (out / f"{stem}.json").write_text(json.dumps(res, indent=1))
    m = res["machine"]
    command = command or f".venv/bin/python benchmarks/profiles/{stem.replace('-', '_')}.py"
    head = (f"{time.strftime('%Y-%m-%d')} on {m['cpu']} ({m['cpus']} CPUs), torch {m['torch']}, "
            f"GPU: {m.get('gpu') or 'none'}, {res['seconds']} s. "
            f"Command: `{command}` ({method}).")  # fmt: skip
    md = out / f"{stem}.md"
    md.write_text("\n".join([f"# {title}", "", head, "", *body]) + "\n")
    return md


def summary_bullets(summary: dict[str, dict[str, Any]]) -> list[str]:
    """A profile's summary as Markdown bullets: ``* name: figure value, ...`` per entry (underscores in the
    figures' names as spaces, numbers in ``g`` format, ``-`` for None)."""
    return [f"* {k}: " + ", ".join(f"{a.replace('_', ' ')} {'-' if b is None else format(b, 'g')}"
                                   for a, b in v.items()) for k, v in summary.items()]  # fmt: skip


def peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def geometry_world(tmp: Path, seed: int = 101) -> Scene:
    """The geometry bench's world (seed 101); the perturbed-camera acceptance uses another seed, a world
    nothing was tuned on."""
    generate_world(
        SynthConfig(shapes=10, views=12, size=128, seed=seed, families=["chair", "sofa", "stool", "table", "shelf"]),
        tmp / f"geo{seed}",
    )
    return load_scene(tmp / f"geo{seed}")


def geometry_instances(scene: Scene, n: int | None = None) -> list[Any]:
    """The instances the geometry benches reconstruct: those with five or more parts (enough oracle
    keypoints to factorize), in the world's order, the first ``n`` (all when None)."""
    return [i for i in scene.truth.instances if len(i.parts) >= 5][:n]


def search_inputs(scene: Scene, inst: Any) -> dict[str, Any]:
    """The geometry bench's start for one instance (its world: 12 views, 128 px): keypoints from the oracle, corrupted
    (2 px noise, 20 % drops on top of occlusion, 5 % outliers; seeded by the instance id), the views with 3
    or more, the points seen twice or more, the rigid factorization and both depth-reversal twins' level
    cameras. Keys: ``masks`` (of the kept views), ``twins`` (inits), ``twin_pairs`` (as
    :func:`~miner_core.geometry.upright.upright_twins` gives them), ``W`` (2F, P), ``inliers`` (F, P),
    ``fact``, ``keep``, ``good_pts``, ``visibility``, ``keypoints``, ``gt`` (the true mesh); ``error`` instead
    of the factorization's keys when it fails."""
    from miner_core.geometry.factorization import measurement_matrix, rigid_factorization
    from miner_core.geometry.upright import upright_twins
    from miner_core.io.images import read_mask
    from miner_core.synthetic.oracle_keypoints import corrupt_keypoints

    ims = scene.images_of(inst.id)
    kp = corrupt_keypoints(scene, ims, np.random.default_rng(inst.id))
    keep = [k for k in range(len(ims)) if kp.visible[k].sum() >= 3]
    pts = kp.points[keep]
    good_pts = np.isfinite(pts).all(2).sum(0) >= 2
    W, vis = measurement_matrix(pts[:, good_pts])
    seen = float(vis.mean()) if vis.size else 0.0  # no view keeps 3 keypoints: the factorization below says so
    out: dict[str, Any] = {"keep": keep, "good_pts": good_pts, "W": W, "visibility": seen,
                           "keypoints": kp, "gt": load_mesh(scene.path(inst.mesh)), "fact": None}  # fmt: skip
    try:
        fact = rigid_factorization(W, vis)
    except ShapeMinerError as e:
        return {**out, "error": str(e)}
    pairs = upright_twins(fact, W, scene.size, scene.size)
    masks = [read_mask(scene.path(ims[k].mask)) for k in keep]
    return {**out, "fact": fact, "inliers": fact.inliers, "twin_pairs": pairs, "twins": [tw for _, tw in pairs],
            "masks": masks}  # fmt: skip


