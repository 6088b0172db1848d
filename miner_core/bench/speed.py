"""Benchmark suite ``speed`` (issue 17): seconds per cluster of the pose search and bundle adjustment beside
the F1 they reach, as ratios against the previous code measured in the same run, and embedding throughput.

* **Clusters.** The geometry bench's inputs (:func:`miner_core.bench.search_inputs`: 12 views at 128 px,
  cameras factorized from corrupted oracle keypoints, both depth-reversal twins) on the geometry world
  (seed 101, where the race's settings were chosen) and on two held-out worlds (seeds 202 and 203: six
  held-out clusters, since one cluster's F1 moves by up to 0.15 with the order of float summation and a mean
  over three moves by 0.03-0.04), the first ``n_instances`` instances with five or more parts of each.
  Each tree -- the previous code (``git archive`` of :data:`PREVIOUS_REVISION` into a temporary folder)
  and this one -- runs
  :func:`~miner_core.recon.pose_search.search_poses` with its own defaults in a fresh process with the same
  torch threads, one world after the other, alternating, so that both see the same machine; F1@0.05
  after alignment as the geometry bench measures it. Each tree runs ``repeats`` times (2 by default,
  ``SHAPEMINER_SPEED_REPEATS``), the order of the two trees swapped each time, and each cluster's seconds are
  the median of its runs: one cluster's time varies by a third between runs on a shared 2-core machine
  (``benchmarks/profiles/reselect-warm.md``).
* **Embedding.** Seconds per image of :func:`~miner_core.features.embed.embed_arrays` with 0 and with 10
  augmentations for each backbone whose weights are here (masked 640x480 images, batches of
  :data:`~miner_core.features.embed.EMBED_BATCH`; with 10 augmentations also at the other
  :data:`EMBED_BATCH_SIZES`): the images are resized and cropped to the backbone's size once, before the
  augmentations, and the augmentations of several images share a forward pass.
* **GPU.** With CUDA present: one ``reconstruct`` per field backend (grid, mlp) from the true cameras with
  its seconds, peak GPU memory and mean GPU utilisation (:func:`field_figures`), the embeddings on the GPU
  (and the DINOv2 backbone in float16), and the same clusters on the GPU; otherwise recorded as not
  measured. ``SHAPEMINER_SPEED_GPU_ONLY=1`` skips the CPU figures and times one cluster per world on the
  GPU (a device check has minutes, not the CPU part's twenty).
"""

from __future__ import annotations

import dataclasses
import json
import os
import pickle
import subprocess
import sys
import tarfile
import tempfile
import threading
import time
from collections.abc import Sequence
from io import BytesIO
from pathlib import Path
from typing import Any

import numpy as np

from miner_core.bench.common import geometry_instances, geometry_world, search_inputs

PREVIOUS_REVISION = "522bcec"
"""The last commit before issue 17's changes to the pose search (the candidate race, batched coherence
trials); ``SHAPEMINER_SPEED_PREVIOUS`` overrides it."""

WORLDS = ((101, "chosen on"), (202, "held out"), (203, "held out"))
"""(seed, role) of the geometry worlds whose clusters are timed."""

CHILD = r"""
import json, pickle, sys, time
import torch
root, inputs, out, threads = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
torch.set_num_threads(threads)
import miner_core
assert miner_core.__file__.startswith(root), (miner_core.__file__, root)
from miner_core.metrics.shape import evaluate_shape
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig
from miner_core.recon.pose_search import search_poses
try:
    from miner_core.geometry.cameras import Camera
except ImportError:  # revisions before issue 18's package layout
    from miner_core.cameras import Camera
from miner_core.geometry.init import PerspectiveInit
def twin(t):
    return PerspectiveInit([Camera(**c) for c in t["cameras"]], t["points"], t["residuals"], t["reflected"],
                           t["refined"])
torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # its first use imports torch._dynamo (seconds): not timed
rows = []
for d in pickle.load(open(inputs, "rb")):
    t0 = time.perf_counter()
    twins = [twin(t) for t in d["twins"]]
    found = search_poses(d["masks"], twins, d["W"], d["inliers"], ReconConfig(device=d["device"]))
    seconds = time.perf_counter() - t0
    res = found.best.result
    f1 = float(evaluate_shape(extract_mesh(res.field, d["masks"], res.cameras).mesh, d["gt"], align=True).f1)
    rows.append({"instance": d["instance"], "seconds": round(seconds, 2), "f1": round(f1, 4),
                 "chosen": found.best.chosen, "steps": int(sum(len(r.losses) for r in found.best.runs.values()))})
json.dump(rows, open(out, "w"))
"""


def _repo_root() -> Path:
    return Path(__file__).resolve().parents[2]  # miner_core/bench/speed.py -> the repository


def previous_tree(rev: str, dest: Path) -> Path:
    """``miner_core`` at git revision ``rev`` extracted under ``dest`` (returned); raises RuntimeError with
    git's message when the repository or the revision is not there."""
    proc = subprocess.run(
        ["git", "-C", str(_repo_root()), "archive", rev, "miner_core"], capture_output=True, check=False
    )
    if proc.returncode != 0:
        raise RuntimeError(f"git archive {rev}: {proc.stderr.decode(errors='replace').strip()}")
    with tarfile.open(fileobj=BytesIO(proc.stdout)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def _run_tree(root: Path, inputs: Path, out: Path, threads: int) -> list[dict[str, Any]]:
    """Run :data:`CHILD` with ``root``'s ``miner_core`` first on the path (``python -c`` puts its working
    folder first, so it runs in ``root``)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])}
    subprocess.run([sys.executable, "-c", CHILD, str(root), str(inputs), str(out), str(threads)], env=env,
                   check=True, cwd=root)  # fmt: skip
    rows: list[dict[str, Any]] = json.loads(out.read_text())
    return rows


def child_input(d: dict[str, Any]) -> dict[str, Any]:
    """What :data:`CHILD` needs of one cluster's :func:`~miner_core.bench.common.search_inputs`, as plain
    arrays and dicts (the cameras' fields, each twin's fields), so that a revision whose classes live in other
    modules unpickles it too."""
    twins = [
        {"cameras": [dataclasses.asdict(c) for c in tw.cameras], "points": tw.points, "residuals": tw.residuals,
         "reflected": tw.reflected, "refined": tw.refined}
        for tw in d["twins"]
    ]  # fmt: skip
    return {"masks": d["masks"], "W": d["W"], "inliers": d["inliers"], "gt": d["gt"], "twins": twins,
            "instance": d["instance"], "device": d["device"]}  # fmt: skip


def speed_rows(
    world: int, role: str, prev: list[list[dict[str, Any]]], now: list[list[dict[str, Any]]]
) -> list[dict[str, Any]]:
    """One row per cluster from each tree's repeated runs (``prev[k]``, ``now[k]``: run k's rows, in the
    same cluster order): the median seconds of each tree and their ratio, every run's seconds, and F1, steps
    and the kept start of the first run (the runs are deterministic: ``repeat_differs`` says where a later
    run disagreed)."""
    rows = []
    for c, (a, b) in enumerate(zip(prev[0], now[0], strict=True)):
        sp = [run[c]["seconds"] for run in prev]
        sn = [run[c]["seconds"] for run in now]
        same = all((run[c]["f1"], run[c]["steps"]) == (a["f1"], a["steps"]) for run in prev) and all(
            (run[c]["f1"], run[c]["steps"]) == (b["f1"], b["steps"]) for run in now
        )
        mp, mn = float(np.median(sp)), float(np.median(sn))
        rows.append({"world": world, "role": role, "instance": a["instance"],
                     "seconds_previous": round(mp, 2), "seconds": round(mn, 2), "ratio": round(mn / mp, 3),
                     "seconds_previous_runs": sp, "seconds_runs": sn,
                     "f1_previous": a["f1"], "f1": b["f1"], "f1_change": round(b["f1"] - a["f1"], 4),
                     "steps_previous": a["steps"], "steps": b["steps"],
                     "chosen_previous": a["chosen"], "chosen": b["chosen"], "repeat_differs": not same})  # fmt: skip
    return rows


def _clusters(n_instances: int, threads: int, device: str, tmp: Path, repeats: int) -> dict[str, Any]:
    rev = os.environ.get("SHAPEMINER_SPEED_PREVIOUS", PREVIOUS_REVISION)
    given = os.environ.get("SHAPEMINER_SPEED_PREVIOUS_TREE")  # an extracted tree, where there is no .git
    if given:
        prev_root = Path(given)
        if not (prev_root / "miner_core").is_dir():
            return {"skipped": f"SHAPEMINER_SPEED_PREVIOUS_TREE={given} holds no miner_core folder"}
    else:
        try:
            prev_root = previous_tree(rev, tmp / "previous")
        except RuntimeError as e:
            return {"skipped": str(e)}
    rows: list[dict[str, Any]] = []
    for seed, role in WORLDS:
        scene = geometry_world(tmp / f"world-{seed}", seed=seed)
        inputs = [
            {**search_inputs(scene, inst), "instance": inst.id, "device": device}
            for inst in geometry_instances(scene, n_instances)
        ]
        pk = tmp / f"inputs-{seed}.pkl"
        pk.write_bytes(pickle.dumps([child_input(d) for d in inputs if "error" not in d]))
        prev: list[list[dict[str, Any]]] = []
        now: list[list[dict[str, Any]]] = []
        for k in range(repeats):  # the trees alternate, and so does which goes first
            for tree in ("prev", "now") if k % 2 == 0 else ("now", "prev"):
                root, runs = (prev_root, prev) if tree == "prev" else (_repo_root(), now)
                runs.append(_run_tree(root, pk, tmp / f"{tree}-{seed}-{k}.json", threads))
        rows += speed_rows(seed, role, prev, now)
    out: dict[str, Any] = {"previous_revision": rev, "repeats": repeats, "rows": rows}
    for role in dict.fromkeys(role for _, role in WORLDS):
        sel = [r for r in rows if r["role"] == role]
        if not sel:
            continue
        key = role.replace(" ", "_")
        out[key] = {
            "seconds_per_cluster_previous": round(float(np.mean([r["seconds_previous"] for r in sel])), 2),
            "seconds_per_cluster": round(float(np.mean([r["seconds"] for r in sel])), 2),
            "ratio": round(
                float(np.mean([r["seconds"] for r in sel]) / np.mean([r["seconds_previous"] for r in sel])), 3
            ),
            "f1_previous": round(float(np.mean([r["f1_previous"] for r in sel])), 4),
            "f1": round(float(np.mean([r["f1"] for r in sel])), 4),
        }
        out[key]["f1_change"] = round(out[key]["f1"] - out[key]["f1_previous"], 4)
    return out


EMBED_BATCH_SIZES = (8, 16, 32)
"""Batch sizes the embedding with 10 augmentations is timed at (the default batch among them)."""


def _embedding(device: str, half: bool = False) -> dict[str, Any]:
    """Seconds per image with 0 and 10 augmentations (at :data:`~miner_core.features.embed.EMBED_BATCH`) for
    each backbone whose weights are here, and with 10 augmentations at each of :data:`EMBED_BATCH_SIZES`."""
    import torch

    from miner_core.errors import WeightsMissingError
    from miner_core.features.backbones import BACKBONES
    from miner_core.features.embed import EMBED_BATCH, embed_arrays
    from miner_core.settings import Settings

    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, size=(480, 640, 3), dtype=np.uint8) for _ in range(16)]
    masks = [np.pad(np.ones((300, 360), bool), ((90, 90), (140, 140))) for _ in imgs]
    out: dict[str, Any] = {"device": device, "threads": torch.get_num_threads(), "images": len(imgs),
                           "batch_size": EMBED_BATCH}  # fmt: skip

    def seconds_per_image(bb: Any, n_aug: int, batch: int) -> float:
        with torch.autocast("cuda", dtype=torch.float16, enabled=half):
            embed_arrays(imgs[:2], bb, n_aug, masks[:2], batch_size=batch)  # warm-up
            if device == "cuda":
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            embed_arrays(imgs, bb, n_aug, masks, batch_size=batch)
            if device == "cuda":
                torch.cuda.synchronize()
        return round((time.perf_counter() - t0) / len(imgs), 4)

    for name in ("silhouette", "dinov2_vits14_focus"):
        try:
            bb = BACKBONES.get(name)(None, Settings().weights_dir, device, False)
        except WeightsMissingError as e:
            out[name] = {"skipped": str(e)}
            continue
        per: dict[str, float] = {
            "seconds_per_image_0_augmentations": seconds_per_image(bb, 0, EMBED_BATCH),
            "seconds_per_image_10_augmentations": seconds_per_image(bb, 10, EMBED_BATCH),
        }
        per["images_per_second_10_augmentations"] = round(1 / per["seconds_per_image_10_augmentations"], 2)
        per["cost_of_10_augmentations_x"] = round(
            per["seconds_per_image_10_augmentations"] / per["seconds_per_image_0_augmentations"], 2
        )
        for batch in EMBED_BATCH_SIZES:
            if batch != EMBED_BATCH:
                per[f"seconds_per_image_10_augmentations_batch_{batch}"] = seconds_per_image(bb, 10, batch)
        out[name] = per
    return out


NVIDIA_SMI_QUERY = ("nvidia-smi", "--query-gpu=utilization.gpu", "--format=csv,noheader,nounits", "--id=0")


class UtilisationSampler:
    """Mean GPU utilisation (percent) while a block runs: ``command`` (nvidia-smi's query of GPU 0 by default)
    every ``interval`` seconds on a thread; :attr:`mean` is None when the command is missing or never printed a
    number. Use as a context manager."""

    def __init__(self, command: Sequence[str] = NVIDIA_SMI_QUERY, interval: float = 0.1) -> None:
        self.command, self.interval = list(command), interval
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                out = subprocess.run(self.command, capture_output=True, text=True, timeout=5, check=False).stdout
            except (OSError, subprocess.TimeoutExpired):
                return
            try:
                self.samples.append(float(out.split()[0]))
            except (IndexError, ValueError):
                pass
            self._stop.wait(self.interval)

    def __enter__(self) -> UtilisationSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()

    @property
    def mean(self) -> float | None:
        return round(float(np.mean(self.samples)), 1) if self.samples else None


def field_figures(device: str, tmp: Path, iters: int | None = None) -> dict[str, Any]:
    """Seconds, peak GPU memory (MiB, CUDA only) and mean GPU utilisation of one ``reconstruct`` per field
    backend (grid, mlp) on ``device``: the geometry world's first cluster with five or more parts, from its
    true cameras (``iters`` steps, default the defaults')."""
    import torch

    from miner_core.io.images import read_mask
    from miner_core.recon.optimize import ReconConfig, reconstruct

    scene = geometry_world(tmp / "fields", seed=WORLDS[0][0])
    inst = geometry_instances(scene, 1)[0]
    ims = scene.images_of(inst.id)
    masks = [read_mask(scene.path(i.mask)) for i in ims]
    cams = [scene.camera(i) for i in ims]
    cuda = device == "cuda"
    out: dict[str, Any] = {"device": device, "instance": inst.id, "views": len(ims)}
    for backend in ("grid", "mlp"):
        cfg = ReconConfig(backend=backend, device=device)
        if iters:
            cfg = dataclasses.replace(cfg, iters=iters)
        reconstruct(masks, cams, dataclasses.replace(cfg, iters=2))  # warm-up: allocator, kernels, first Adam
        if cuda:
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
        with UtilisationSampler() as util:
            t0 = time.perf_counter()
            res = reconstruct(masks, cams, cfg)
            if cuda:
                torch.cuda.synchronize()
            seconds = time.perf_counter() - t0
        out[backend] = {"seconds": round(seconds, 2), "steps": len(res.losses),
                        "peak_memory_mib": round(torch.cuda.max_memory_allocated() / 2**20, 1) if cuda else None,
                        "gpu_utilisation_percent": util.mean}  # fmt: skip
    return out


def bench_speed(n_instances: int = 3, repeats: int | None = None) -> dict[str, Any]:
    """See the module docstring; ``repeats`` (default ``$SHAPEMINER_SPEED_REPEATS``, else 2) runs of each tree."""
    import torch

    repeats = repeats or int(os.environ.get("SHAPEMINER_SPEED_REPEATS", "2"))
    gpu_only = os.environ.get("SHAPEMINER_SPEED_GPU_ONLY", "") == "1"
    threads = torch.get_num_threads()
    with tempfile.TemporaryDirectory(prefix="shapeminer-speed-") as t:
        skipped: dict[str, Any] = {"skipped": "SHAPEMINER_SPEED_GPU_ONLY=1"}
        clusters = skipped if gpu_only else _clusters(n_instances, threads, "cpu", Path(t), repeats)
        gpu: dict[str, Any] = {"skipped": "no CUDA device on this machine"}
        if torch.cuda.is_available():
            gpu_clusters = 1 if gpu_only else n_instances
            gpu = {"device_name": torch.cuda.get_device_name(0), "fields": field_figures("cuda", Path(t)),
                   "embedding": _embedding("cuda"), "embedding_float16": _embedding("cuda", half=True),
                   "clusters": _clusters(gpu_clusters, threads, "cuda", Path(t) / "gpu", repeats)}  # fmt: skip
    embedding = skipped if gpu_only else _embedding("cpu")
    summary: dict[str, Any] = {"torch_threads": threads}
    for key in ("chosen_on", "held_out"):
        if key in clusters:
            summary[f"clusters_{key}"] = clusters[key]
    if "skipped" in clusters:
        summary["clusters"] = f"not measured: {clusters['skipped']}"
    for name in ("silhouette", "dinov2_vits14_focus") if "skipped" not in embedding else ():
        e: dict[str, Any] = embedding.get(name, {})
        summary[f"embedding_{name}"] = e if "skipped" not in e else f"not measured: {e['skipped']}"
    summary["gpu"] = gpu.get("device_name", gpu.get("skipped"))
    return {
        "summary": summary,
        "instances": clusters.get("rows", []),
        "clusters": clusters,
        "embedding": embedding,
        "gpu": gpu,
        "targets": {"clusters_held_out": "f1 within 0.01 of the previous code"},
    }
