"""Group a folder of images by shape: masks -> embeddings -> clustering (the front of the mining flow).

:func:`group_folder` is what ``shapeminer cluster`` runs; its :class:`Grouping` is written as
``{"images": [{"file", "cluster"}], "clusters": [{"id", "size", "files"}], "threshold", "sweep",
"backbone", "fallbacks", "skipped", "rigid_groups"}`` (cluster ids by decreasing size; null for an image in
no usable cluster or skipped; ``rigid_groups``: null when not asked for, else what merging the clusters that
point tracks register together found and changed, :mod:`miner_core.features.rigid_groups`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from miner_core.errors import InputError
from miner_core.features.backbones import Backbone, Fallback, resolve_backbone
from miner_core.features.clusterers import ClusterConfig, ClusteringResult, cluster_embeddings, prepare
from miner_core.features.collection import Collection, load_collection
from miner_core.features.embed import Embeddings, embed_collection
from miner_core.features.masks import DEFAULT_MASK_METHOD, resolve_masker
from miner_core.features.rigid_groups import RigidGroupConfig, register_clusters

Progress = Callable[[str, int, int], None]


@dataclass
class Grouping:
    """Clusters of a folder with everything needed to audit them."""

    names: list[str]
    clustering: ClusteringResult
    backbone: str
    fallbacks: list[Fallback] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    rigid_groups: dict[str, Any] | None = None

    def cluster_of(self) -> dict[str, int | None]:
        """File name -> cluster id (None: no usable cluster)."""
        return {n: (int(c) if c >= 0 else None) for n, c in zip(self.names, self.clustering.labels, strict=True)}

    def to_json(self) -> dict[str, Any]:
        of = self.cluster_of()
        images = [{"file": n, "cluster": of[n]} for n in self.names]
        images += [{"file": n, "cluster": None, "skipped": r} for n, r in self.skipped]
        clusters = [
            {"id": k, "size": len(files), "files": files}
            for k in range(self.clustering.n_clusters)
            for files in [[n for n in self.names if of[n] == k]]
        ]
        return {
            "images": images,
            "clusters": clusters,
            "threshold": self.clustering.threshold,
            "method": self.clustering.method,
            "sweep": [asdict(s) for s in self.clustering.sweep],
            "backbone": self.backbone,
            "fallbacks": [asdict(f) for f in self.fallbacks],
            "skipped": [{"file": n, "reason": r} for n, r in self.skipped],
            "rigid_groups": self.rigid_groups,
        }


def no_cluster_reason(grouping: dict[str, Any], min_size: int) -> str | None:
    """Why a grouping (:meth:`Grouping.to_json`) holds no cluster to reconstruct, in words a user acts on;
    None when it holds one. The sweep's largest cluster at any threshold says how near it came."""
    if grouping["clusters"]:
        return None
    used = sum(1 for im in grouping["images"] if not im.get("skipped"))
    if used == 0:
        return "no image could be used (every one was skipped; see the reasons of the images not used)"
    best = max(grouping.get("sweep") or [{}], key=lambda st: st.get("largest", 0))
    largest = int(best.get("largest", 0))
    near = f": the largest group held {largest} of the {used} images used" if largest else ""
    return (f"no group of at least {min_size} images that look alike at any distance threshold of the "
            f"sweep{near}; lower the minimum cluster size (--min-size, min_size) or add more views of each "
            "object")  # fmt: skip


def collection_for(
    folder: Path,
    backbone: Backbone,
    mask_dir: Path | None = None,
    mask_method: str | None = None,
    mask_options: dict[str, Any] | None = None,
    strict: bool = False,
    progress: Progress | None = None,
) -> tuple[Collection, list[Fallback]]:
    """Read ``folder`` with the masks ``backbone`` needs: from ``mask_dir``; else from ``mask_method`` when
    given; else, for the stand-in (which reads silhouettes), from ``u2net`` (falling back to ``grabcut``,
    recorded); else unmasked."""
    fallbacks: list[Fallback] = []
    masker = None
    if mask_dir is None and (mask_method is not None or backbone.name == "silhouette"):
        method = mask_method or DEFAULT_MASK_METHOD
        rm = resolve_masker(method, strict=strict, backbone=backbone, **(mask_options or {}))
        masker = rm.masker
        if rm.fallback is not None:
            fallbacks.append(rm.fallback)
    col = load_collection(
        folder, mask_dir, masker, progress=(lambda d, t: progress("masks", d, t)) if progress else None
    )
    return col, fallbacks


def group_folder(
    folder: Path,
    mask_dir: Path | None = None,
    embeddings: Path | None = None,
    backbone: str = "dino_vits8",
    weights: Path | None = None,
    weights_dir: Path = Path("shapeminer-data/weights"),
    device: str = "cpu",
    augmentations: int = 10,
    mask_method: str | None = None,
    mask_options: dict[str, Any] | None = None,
    strict: bool = False,
    cluster: ClusterConfig | None = None,
    seed: int = 0,
    progress: Progress | None = None,
    register: RigidGroupConfig | None = None,
) -> Grouping:
    """Cluster the images of ``folder`` (see the module docstring).

    With ``embeddings`` (an .npz of :class:`~miner_core.features.embed.Embeddings`), nothing is embedded.
    Otherwise the backbone is resolved (falling back to the stand-in, recorded, unless ``strict``); masks
    come from ``mask_dir``, else from ``mask_method`` when given, else -- for the stand-in, which needs
    silhouettes -- from the mask method ``u2net`` (falling back to ``grabcut``, recorded). With ``register``,
    the clusters that point tracks register together are merged (:mod:`~miner_core.features.rigid_groups`;
    what was found and changed, or why nothing was tried, is the grouping's ``rigid_groups``).
    """
    cfg = cluster or ClusterConfig()
    fallbacks: list[Fallback] = []
    col = None
    if embeddings is not None:
        emb = Embeddings.load(embeddings)
        name = f"embeddings file {embeddings}"
    else:
        rb = resolve_backbone(backbone, weights, weights_dir, device, strict=strict)
        if rb.fallback is not None:
            fallbacks.append(rb.fallback)
        name = rb.backbone.name
        col, mask_fallback = collection_for(
            folder, rb.backbone, mask_dir, mask_method, {"device": device, **(mask_options or {})}, strict, progress
        )
        fallbacks += mask_fallback
        emb = embed_collection(
            col, rb.backbone, augmentations, seed, progress=(lambda d, t: progress("embed", d, t)) if progress else None
        )
    if len(emb.names) == 0:
        raise InputError(folder, "nothing to cluster")
    res = cluster_embeddings(emb.embeddings, cfg)
    rigid = None
    if register is not None:
        res, rigid = _regrouped(col, emb, res, cfg, register, progress)
    return Grouping(emb.names, res, name, fallbacks, emb.skipped, rigid)


def _regrouped(
    col: Collection | None,
    emb: Embeddings,
    res: ClusteringResult,
    cfg: ClusterConfig,
    register: RigidGroupConfig,
    progress: Progress | None,
) -> tuple[ClusteringResult, dict[str, Any]]:
    """``res`` with the clusters merged by rigid groups of ``col``'s embedded images
    (:func:`~miner_core.features.rigid_groups.register_clusters`), and its record: pairs matched, groups and
    merges by file name, seconds; or ``res`` unchanged with the reason nothing was tried."""
    if col is None or col.masks is None:
        return res, {"tried": False, "reason": "no masked images (precomputed embeddings or an unmasked folder)"}
    at = {n: k for k, n in enumerate(col.names)}
    rows = [at[n] for n in emb.names]
    unit = prepare(emb.embeddings, ClusterConfig(metric="cosine", standardize=cfg.standardize))
    rc = replace(register, min_size=cfg.min_size)
    rg = register_clusters([col.images[k] for k in rows], [col.masks[k] for k in rows], res.labels, unit, rc, progress)
    names = emb.names
    record = {
        "tried": True, "pairs": rg.pairs, "verified_pairs": rg.verified_pairs, "tracks": rg.tracks,
        "groups": [[names[i] for i in g] for g in rg.groups], "clusters_before": res.n_clusters,
        "merged": rg.merges, "attached": [{"file": names[i], "cluster": c} for i, c in rg.attached],
        "created": rg.created, "seconds": round(rg.seconds, 2),
    }  # fmt: skip
    return replace(res, labels=rg.labels), record
