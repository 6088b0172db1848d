"""The ``features`` benchmark suite (registered into :data:`miner_core.bench.runner.SUITES`).

Figures: clustering NMI / ARI on a seeded synthetic world with the weights-free stand-in, with and
without augmentation pooling, at several thresholds (the layout of the paper's Table 3) and with the
automatic sweep; the oracle ablations (co-part keypoints from part-mask features; clustering of a known
mixture); clustering seconds and peak memory for 1k, 10k and 100k embeddings of 1152 dimensions (each in
its own process, so that peak memory is that size's own); embedding throughput on CPU. The same table,
co-part keypoint recovery (true part anchors within 5 % of the image) and throughput for the DINOv2-
initialised backbone when it is installed (``shapeminer models fetch``), beside the stand-in's.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from miner_core.bench.common import peak_rss_mib
from miner_core.features.clusterers import ClusterConfig, cluster_embeddings
from miner_core.metrics.clustering import clustering_scores

TABLE_THRESHOLDS = (0.4, 0.5, 0.6, 0.7, 0.8)


def cluster_scale(n: int, dim: int = 1152, clusters: int | None = None) -> dict[str, Any]:
    """Cluster ``n`` mixture embeddings (``n / 20`` clusters of ~20 images) and time it (run in a child
    process by the bench; prints nothing)."""
    import resource

    from miner_core.synthetic.oracle_features import mixture_embeddings

    mix = mixture_embeddings(n, dim, clusters or max(2, n // 20), noise=0.6, seed=1)
    rss_data = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    t0 = time.perf_counter()
    res = cluster_embeddings(mix.embeddings, ClusterConfig(min_size=5, standardize=False))
    seconds = time.perf_counter() - t0
    pred = [int(c) if c >= 0 else None for c in res.labels]
    sc = clustering_scores(mix.labels.tolist(), pred)
    return {
        "n": n,
        "dim": dim,
        "method": res.method,
        "seconds": round(seconds, 2),
        "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "data_rss_mib": round(rss_data, 1),
        "nmi": round(sc.nmi, 4),
    }


def _child(n: int) -> dict[str, Any]:
    code = f"import json; from miner_core.bench.features import cluster_scale; print(json.dumps(cluster_scale({n})))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return dict(json.loads(out.stdout.strip().splitlines()[-1]))


def _world(tmp: Path, seed: int) -> Any:
    from miner_core.synthetic.scene import load_scene
    from miner_core.synthetic.world import SynthConfig, generate_world

    generate_world(SynthConfig(shapes=12, views=10, size=128, seed=seed), tmp / f"w{seed}")
    return load_scene(tmp / f"w{seed}")


def _clustering_table(scene: Any, backbone: Any = None) -> dict[str, Any]:
    from miner_core.features.collection import load_collection
    from miner_core.features.embed import embed_collection
    from miner_core.features.standin import SilhouetteBackbone

    backbone = backbone if backbone is not None else SilhouetteBackbone()
    col = load_collection(scene.root / "images", scene.root / "masks")
    truth = {Path(im.file).name: im.instance for im in scene.truth.images}
    y = [truth[n] for n in col.names]
    rows: dict[str, Any] = {}
    seconds: dict[str, float] = {}
    for aug in (0, 10):
        t0 = time.perf_counter()
        emb = embed_collection(col, backbone, aug, seed=0)
        seconds[f"augmentations_{aug}"] = round(time.perf_counter() - t0, 2)
        key = "with_augmentation" if aug else "without_augmentation"
        table = {}
        for t in TABLE_THRESHOLDS:
            res = cluster_embeddings(emb.embeddings, ClusterConfig(thresholds=(t,), min_size=1))
            sc = clustering_scores(y, res.labels.tolist())
            table[str(t)] = {"nmi": round(sc.nmi, 4), "ari": round(sc.ari, 4), "clusters": sc.n_clusters}
        auto = cluster_embeddings(emb.embeddings, ClusterConfig())
        pred = [int(c) if c >= 0 else None for c in auto.labels]
        sc = clustering_scores(y, pred)
        table["auto"] = {
            "nmi": round(sc.nmi, 4),
            "ari": round(sc.ari, 4),
            "threshold": auto.threshold,
            "clusters": auto.n_clusters,
            "clustered_share": round(float((auto.labels >= 0).mean()), 3),
        }
        rows[key] = table
    rows["embedding_seconds"] = seconds
    rows["images"] = len(col.names)
    rows["instances"] = len(set(y))
    return rows


def _copart_oracle(scene: Any, fixed_k: bool, patch: int, stride: int) -> dict[str, Any]:
    from miner_core.features.copart import CopartConfig, copart_segments
    from miner_core.synthetic.oracle_features import keypoint_recovery, part_features

    rng = np.random.default_rng(0)
    hits, total = 0.0, 0
    per = []
    for inst in scene.truth.instances:
        ims = scene.images_of(inst.id)
        f, s = part_features(scene, ims, patch=patch, stride=stride, noise=0.1, rng=rng)
        cfg = CopartConfig(n_segments=len(inst.parts) if fixed_k else None)
        res = copart_segments(f, s, patch, stride, cfg)
        share, n = keypoint_recovery(res.points, scene, ims, tolerance=0.05 * scene.size)
        hits += share * n
        total += n
        per.append({"instance": inst.id, "family": inst.family, "share": round(share, 3), "segments": res.n_segments})
    return {"share_within_5pct": round(hits / max(total, 1), 4), "visible_parts": total, "instances": per}


def _copart_backbone(scene: Any, backbone: Any) -> dict[str, Any]:
    """Co-part keypoints from a real backbone on each instance's images (true masks): the share of visible
    true part anchors with a keypoint within 5 % of the image size (the oracle's figure, same scorer)."""
    from miner_core.features.copart import keypoints_from_backbone
    from miner_core.io.images import read_mask, read_rgb
    from miner_core.synthetic.oracle_features import keypoint_recovery

    hits, total, per = 0.0, 0, []
    t0 = time.perf_counter()
    n_img = 0
    for inst in scene.truth.instances:
        ims = scene.images_of(inst.id)
        kp = keypoints_from_backbone([read_rgb(scene.path(i.file)) for i in ims], backbone,
                                     [read_mask(scene.path(i.mask)) for i in ims])  # fmt: skip
        n_img += len(ims)
        share, n = keypoint_recovery(kp.points, scene, ims, tolerance=0.05 * scene.size)
        hits += share * n
        total += n
        per.append({"instance": inst.id, "family": inst.family, "share": round(share, 3),
                    "segments": kp.copart.n_segments})  # fmt: skip
    return {"share_within_5pct": round(hits / max(total, 1), 4), "visible_parts": total, "instances": per,
            "seconds_per_image": round((time.perf_counter() - t0) / max(n_img, 1), 3)}  # fmt: skip


class _WorldFigures(NamedTuple):
    """The figures measured on the synthetic world of :func:`_world_figures` (each a dict as its function
    returns it; the DINOv2 ones None when that backbone is not installed)."""

    table: dict[str, Any]  # the stand-in's clustering table (:func:`_clustering_table`)
    dinov2_table: dict[str, Any] | None  # the same for DINOv2
    dinov2_copart: dict[str, Any] | None  # co-part keypoints from DINOv2 (:func:`_copart_backbone`)
    standin_copart: dict[str, Any]  # co-part keypoints from the stand-in
    oracle_fixed_k: dict[str, Any]  # the co-part oracle (:func:`_copart_oracle`), 2 px cells at stride 1
    oracle_vit_grid: dict[str, Any]  # the oracle, 4 px cells at stride 2
    oracle_elbow: dict[str, Any]  # the oracle on that grid with the number of segments chosen by the elbow


def _world_figures(dinov2: Any) -> _WorldFigures:
    """Clustering tables, co-part keypoint recovery and the co-part oracle on a fresh synthetic world (seed
    21, generated in a temporary folder), for the stand-in and for ``dinov2`` when it is not None."""
    from miner_core.features.standin import SilhouetteBackbone

    with tempfile.TemporaryDirectory() as tmp:
        scene = _world(Path(tmp), seed=21)
        table = _clustering_table(scene)
        dtable = _clustering_table(scene, dinov2) if dinov2 is not None else None
        dcopart = _copart_backbone(scene, dinov2) if dinov2 is not None else None
        scopart = _copart_backbone(scene, SilhouetteBackbone())
        # the co-part oracle on two grids of the 128 px images: 2 px cells (the algorithm, nearly free of
        # grid quantisation) and 4 px cells at stride 2 (what ViT-S/8 at stride 4 gives on a 224 px input)
        copart_k = _copart_oracle(scene, True, 2, 1)
        copart_vit = _copart_oracle(scene, True, 4, 2)
        copart_elbow = _copart_oracle(scene, False, 4, 2)
    return _WorldFigures(table, dtable, dcopart, scopart, copart_k, copart_vit, copart_elbow)


def _features_summary(
    w: _WorldFigures, mix_nmi: float, scale: list[dict[str, Any]], through: dict[str, Any]
) -> dict[str, Any]:
    """The suite's headline figures: NMI of the automatic threshold with and without augmentation (stand-in
    and DINOv2), co-part keypoint shares within 5 % of the image (oracle, stand-in, DINOv2), the oracle
    mixture's NMI, clustering seconds and peak resident MiB by number of embeddings, the embedding
    throughput (``through``) and this process's peak resident MiB."""
    table, dtable, dcopart = w.table, w.dinov2_table, w.dinov2_copart
    t_with = table["with_augmentation"]["auto"]
    return {
        "standin_nmi_auto_with_augmentation": t_with["nmi"],
        "standin_nmi_auto_without_augmentation": table["without_augmentation"]["auto"]["nmi"],
        "oracle_copart_share_within_5pct": w.oracle_fixed_k["share_within_5pct"],
        "oracle_copart_share_within_5pct_vit_grid": w.oracle_vit_grid["share_within_5pct"],
        "oracle_copart_share_within_5pct_vit_grid_elbow": w.oracle_elbow["share_within_5pct"],
        "oracle_mixture_nmi": round(mix_nmi, 4),
        "cluster_seconds": {str(r["n"]): r["seconds"] for r in scale},
        "cluster_peak_rss_mib": {str(r["n"]): r["peak_rss_mib"] for r in scale},
        "embedding": through,
        "dinov2_nmi_auto_with_augmentation": dtable["with_augmentation"]["auto"]["nmi"] if dtable else None,
        "dinov2_nmi_auto_without_augmentation": dtable["without_augmentation"]["auto"]["nmi"] if dtable else None,
        "standin_copart_share_within_5pct": w.standin_copart["share_within_5pct"],
        "dinov2_copart_share_within_5pct": dcopart["share_within_5pct"] if dcopart else None,
        "dinov2_copart_seconds_per_image": dcopart["seconds_per_image"] if dcopart else None,
        "peak_rss_mib": round(peak_rss_mib(), 1),
    }


def _features_report(summary: dict[str, Any], w: _WorldFigures, scale: list[dict[str, Any]]) -> dict[str, Any]:
    """The suite's JSON: ``summary``, the Table 3 layouts, embedding seconds, co-part figures, the world's
    size, the oracle runs, the clustering scale runs (``scale``) and the targets."""
    table, dtable = w.table, w.dinov2_table
    return {
        "summary": summary,
        "table3": {k: table[k] for k in ("without_augmentation", "with_augmentation")},
        "table3_dinov2": {k: dtable[k] for k in ("without_augmentation", "with_augmentation")} if dtable else None,
        "embedding_seconds_dinov2": dtable["embedding_seconds"] if dtable else None,
        "copart_dinov2": w.dinov2_copart,
        "copart_standin": w.standin_copart,
        "embedding_seconds": table["embedding_seconds"],
        "world": {"images": table["images"], "instances": table["instances"], "seed": 21},
        "copart_oracle": {
            "fixed_k_patch2_stride1": w.oracle_fixed_k,
            "fixed_k_patch4_stride2": w.oracle_vit_grid,
            "elbow_patch4_stride2": w.oracle_elbow,
            "features": "one-hot part id + N(0, 0.1^2) per cell; saliency = foreground fraction",
        },
        "cluster_scale": scale,
        "targets": {
            "standin_nmi_auto_with_augmentation": ">= 0.7",
            "oracle_copart_share_within_5pct": ">= 0.8",
            "oracle_mixture_nmi": ">= 0.95",
            "cluster_seconds": "100000: <= 60",
            "cluster_peak_rss_mib": "100000: <= 4096",
        },
    }


def bench_features() -> dict[str, Any]:
    """See the module docstring."""
    import torch

    from miner_core.errors import WeightsMissingError
    from miner_core.features.embed import embed_arrays
    from miner_core.features.standin import SilhouetteBackbone
    from miner_core.features.vit import SPECS, ViTBackbone, load_backbone
    from miner_core.settings import get_settings
    from miner_core.synthetic.oracle_features import mixture_embeddings

    # the scale runs first: a child process starts with its parent's peak resident size on Linux, so they must
    # be spawned before any backbone is loaded
    scale = [_child(n) for n in (1000, 10000, 100000)]
    try:
        dinov2: Any = load_backbone("dinov2_vits14_focus", weights_dir=get_settings().weights_dir, allow_download=False)
    except WeightsMissingError:
        dinov2 = None
    world = _world_figures(dinov2)
    mix = mixture_embeddings(600, 1152, 30, noise=0.6, seed=0)
    mres = cluster_embeddings(mix.embeddings, ClusterConfig(min_size=5, standardize=False))
    mix_nmi = clustering_scores(mix.labels.tolist(), [int(c) if c >= 0 else None for c in mres.labels]).nmi
    # embedding throughput: forward passes per second at 224 px (random ViT-S/8 weights: speed only)
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 255, size=(224, 224, 3), dtype=np.uint8) for _ in range(8)]
    masks = [np.pad(np.ones((150, 120), bool), ((37, 37), (52, 52))) for _ in range(8)]
    vit = ViTBackbone(SPECS["dino_vits8"]).eval()
    through: dict[str, Any] = {"device": "cpu", "threads": torch.get_num_threads()}
    timed: list[tuple[str, Any, int]] = [("silhouette", SilhouetteBackbone(), 10), ("dino_vits8", vit, 1)]
    if dinov2 is not None:
        timed.append(("dinov2_vits14_focus", dinov2, 10))
    for name, bb, n_aug in timed:
        t0 = time.perf_counter()
        embed_arrays(imgs, bb, n_aug, masks, batch_size=8)
        dt = time.perf_counter() - t0
        through[f"{name}_forward_per_second"] = round(len(imgs) * n_aug / dt, 2)
        through[f"{name}_images_per_second_10_augmentations"] = round(len(imgs) * n_aug / dt / 10, 3)
    summary = _features_summary(world, mix_nmi, scale, through)
    return _features_report(summary, world, scale)
