"""A mined run scored against the synthetic world's ground truth, from the run's manifest alone (the JSON of
:func:`miner_core.pipeline.mining.export_manifest`), as an independent checker would score it.

- Clustering: NMI, ARI and purity of the manifest's cluster labels against the true instances, over the
  object images of the world (junk images, which have no instance, left out); an image the run left
  unclustered counts as one shared "noise" label, so leaving images out is not free.
- Shapes: each cluster is matched to its majority instance; its mesh (``mesh_path``) is scored against
  that instance's true mesh after CPD similarity alignment (:func:`miner_core.metrics.shape.evaluate_shape`,
  F1 at tau = 0.05 of the normalised scale, Chamfer distance).
"""

from __future__ import annotations

import itertools
from collections import Counter
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from miner_core.io.meshes import load_mesh
from miner_core.metrics.alignment import SimilarityTransform
from miner_core.metrics.clustering import clustering_scores
from miner_core.metrics.shape import evaluate_shape, gt_normalisation
from miner_core.synthetic.scene import Scene

NOISE = -1


@dataclass
class ClusterScore:
    """One cluster of the run: its size, the majority instance (None when it holds only junk) and the share
    of its images showing it, and its shape's reprojection error, acceptance and F1 / CD against the truth."""

    cluster: int
    size: int
    instance: int | None
    family: str | None
    purity: float
    shape_id: int | None
    reprojection_error: float | None
    accepted: bool | None
    views_disagreeing: float | None
    f1: float | None
    cd: float | None
    mesh_path: str | None
    mirror_asymmetry: float | None = None


@dataclass
class RunScore:
    """The run against the truth (module docstring)."""

    nmi: float
    ari: float
    purity: float
    object_images: int
    clustered: int
    instances: int
    clusters: list[ClusterScore]
    transforms: dict[int, SimilarityTransform] = field(default_factory=dict, repr=False)
    """cluster -> the CPD similarity that aligned its mesh to the truth (in the truth's normalised frame)"""

    @property
    def accepted_f1(self) -> list[float]:
        """F1 of every accepted shape."""
        return [c.f1 for c in self.clusters if c.accepted and c.f1 is not None]

    @property
    def shape_f1(self) -> list[float]:
        """F1 of every scored shape, accepted or not."""
        return [c.f1 for c in self.clusters if c.f1 is not None]

    def to_json(self) -> dict[str, Any]:
        acc = self.accepted_f1
        return {
            "nmi": self.nmi,
            "ari": self.ari,
            "purity": self.purity,
            "object_images": self.object_images,
            "clustered": self.clustered,
            "instances": self.instances,
            "shapes": sum(c.shape_id is not None for c in self.clusters),
            "accepted": len(acc),
            "mean_f1_accepted": float(np.mean(acc)) if acc else None,
            "mean_f1_all": float(np.mean(self.shape_f1)) if self.shape_f1 else None,
            "clusters": [asdict(c) for c in self.clusters],
        }


def score_manifest(
    manifest: dict[str, Any], scene: Scene, progress: Callable[[str, int, int], None] | None = None
) -> RunScore:
    """Score the run of ``manifest`` against ``scene`` (module docstring). Images are matched by file name."""
    truth = {Path(im.file).name: im.instance for im in scene.truth.images}
    by_id = {inst.id: inst for inst in scene.truth.instances}
    family = {k: v.family for k, v in by_id.items()}
    label = {im["file"]: im["cluster"] for im in manifest["images"]}
    objects = sorted(f for f, inst in truth.items() if inst is not None)
    y_true = [truth[f] for f in objects]
    y_pred = [NOISE if label.get(f) is None else label[f] for f in objects]
    sc = clustering_scores(y_true, y_pred)
    file_of = {im["id"]: im["file"] for im in manifest["images"]}
    rows, transforms = [], {}
    for n, c in enumerate(manifest["clusters"]):
        members = [truth.get(file_of[i]) for i in c["images"]]
        counts = Counter(m for m in members if m is not None)
        inst, hits = counts.most_common(1)[0] if counts else (None, 0)
        shape = c["shape"]
        f1 = cd = None
        if shape is not None and inst is not None:
            m = evaluate_shape(load_mesh(shape["mesh_path"]), load_mesh(scene.path(by_id[inst].mesh)))
            f1, cd = m.f1, m.cd
            transforms[c["id"]] = m.transform
        rows.append(
            ClusterScore(
                cluster=c["id"],
                size=len(members),
                instance=inst,
                family=family.get(inst) if inst is not None else None,
                purity=hits / len(members) if members else 0.0,
                shape_id=shape["id"] if shape else None,
                reprojection_error=shape["reprojection_error"] if shape else None,
                accepted=shape["accepted"] if shape else None,
                views_disagreeing=shape.get("views_disagreeing") if shape else None,
                mirror_asymmetry=shape.get("mirror_asymmetry") if shape else None,
                f1=f1,
                cd=cd,
                mesh_path=shape["mesh_path"] if shape else None,
            )
        )
        if progress:
            progress("score shapes", n + 1, len(manifest["clusters"]))
    return RunScore(
        nmi=sc.nmi,
        ari=sc.ari,
        purity=sc.purity,
        object_images=len(objects),
        clustered=sum(p != NOISE for p in y_pred),
        instances=len(scene.truth.instances),
        clusters=rows,
        transforms=transforms,
    )


def aligned_to_truth(mesh: trimesh.Trimesh, gt: trimesh.Trimesh, T: SimilarityTransform) -> trimesh.Trimesh:
    """``mesh`` moved by the CPD similarity ``T`` found in ``gt``'s normalised frame, back in ``gt``'s frame
    (so that pictures show it where, and as large as, the truth is)."""
    center, scale = gt_normalisation(gt)
    out = mesh.copy()
    out.vertices = T.apply((np.asarray(mesh.vertices) - center) * scale) / scale + center
    return out


@dataclass
class ThresholdChoice:
    """The acceptance threshold on the converged reprojection loss, chosen on ground truth: a shape counts
    as good when its F1 is at least ``good_f1``; accepting ``loss <= threshold`` is scored by precision
    (good among accepted), recall (accepted among good) and F-beta (beta < 1 weighs precision: the
    catalogue would rather miss a shape than hold a wrong one)."""

    threshold: float
    precision: float
    recall: float
    f_beta: float
    beta: float
    good_f1: float
    n: int
    n_good: int

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def accept_scores(losses: np.ndarray, good: np.ndarray, threshold: float, beta: float) -> tuple[float, float, float]:
    """(precision, recall, F-beta) of accepting ``losses <= threshold`` as a detector of ``good``."""
    return detector_scores(losses <= threshold, good, beta)


def detector_scores(acc: np.ndarray, good: np.ndarray, beta: float) -> tuple[float, float, float]:
    """(precision, recall, F-beta) of the accepted ``acc`` (bool) as a detector of ``good`` (bool)."""
    tp = float(np.sum(acc & good))
    p = tp / acc.sum() if acc.any() else 1.0
    r = tp / good.sum() if good.any() else 1.0
    f = (1 + beta**2) * p * r / (beta**2 * p + r) if p + r > 0 else 0.0
    return p, r, f


def choose_accept_threshold(
    losses: list[float], f1s: list[float], good_f1: float = 0.5, beta: float = 0.5
) -> ThresholdChoice:
    """The threshold of best F-beta over every cut between observed losses (see :class:`ThresholdChoice`);
    the cut is placed midway to the next larger loss, and above the largest by 10 %, so that it does not
    sit on a sample. Ties keep the larger threshold (more shapes at the same score); with no good shape at
    all, the smallest cut (reject all but the best-scoring)."""
    if not losses or len(losses) != len(f1s):
        raise ValueError("need one F1 per loss, and at least one")
    x = np.asarray(losses, dtype=float)
    good = np.asarray(f1s, dtype=float) >= good_f1
    xs = np.unique(x)
    cuts = [(a + b) / 2 for a, b in itertools.pairwise(xs)] + [float(xs[-1]) * 1.1]
    best: tuple[float, float, float, float] | None = None
    for t in cuts:
        p, r, f = accept_scores(x, good, t, beta)
        if best is None or f > best[3] or (f == best[3] and f > 0):
            best = (t, p, r, f)
    assert best is not None
    t, p, r, f = (float(v) for v in best)
    return ThresholdChoice(t, p, r, f, beta, good_f1, len(x), int(good.sum()))
