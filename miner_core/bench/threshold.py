"""The ``threshold`` benchmark suite: the acceptance threshold on the reprojection loss, chosen on ground truth.

Held-out synthetic worlds (seeds the tests and the demo do not use; mixed textures, occluders, watermarks
and junk images, so that some clusters are impure and some reconstructions poor) are mined with the
flow's stages (:func:`miner_core.pipeline.mining.mine_sequential`, the default backbone, the world's masks, every shape
kept), exported as manifests and scored against the truth (:mod:`miner_core.evaluation.run_scoring`). A shape is good
when its F1@0.05 is at least 0.5; the threshold of best F0.5 is chosen
(:func:`~miner_core.evaluation.run_scoring.choose_accept_threshold`) and compared with the paper's 0.4. Writes the
paper's filtering figure to ``benchmarks/threshold.png``.
"""

from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from miner_core.bench.common import peak_rss_mib
from miner_core.evaluation.run_scoring import accept_scores, choose_accept_threshold, detector_scores, score_manifest
from miner_core.pipeline.mining import camera_sources, export_manifest, mine_sequential
from miner_core.render.figures import plot_error_vs_f1
from miner_core.settings import Settings
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world

SEEDS = (201, 202, 203)
PAPER_THRESHOLD = 0.4


def threshold_rows(seeds: tuple[int, ...], tmp: Path, shapes: int = 8, views: int = 10, size: int = 96,
                   iters: int = 800, backbone: str | None = None) -> list[dict[str, Any]]:  # fmt: skip
    """One row per mined shape of the worlds of ``seeds``: its loss, F1, cluster size, purity, mirror asymmetry and
    camera source (its report's ``init.source``). ``backbone``:
    the settings' default (the models of ``shapeminer models fetch``, from this process's weights folder)."""
    from miner_core.settings import get_settings

    here = get_settings()
    rows = []
    for seed in seeds:
        world = tmp / f"world_{seed}"
        generate_world(SynthConfig(shapes=shapes, views=views, size=size, seed=seed, texture_mode="mixed",
                                   junk=0.05, occluders=0.15, watermarks=0.1), world)  # fmt: skip
        st = Settings(data_dir=tmp / f"data_{seed}", database_url=f"sqlite:///{tmp}/cat_{seed}.db",
                      store_url=f"file://{tmp}/store_{seed}", backbone=backbone or here.backbone,
                      weights_dir=here.weights_dir, accept_max_loss=1e9, seed=0)  # fmt: skip
        mine_sequential(world / "images", world / "masks", f"threshold-{seed}", st, min_size=5, iters=iters)
        manifest = export_manifest(st.database_url, st.store_url, f"threshold-{seed}", tmp / f"manifest_{seed}.json")
        score = score_manifest(manifest, load_scene(world))
        sources = camera_sources(st.data_dir, f"threshold-{seed}")
        used = next((f["used"] for f in manifest["run"]["fallbacks"] if f.get("component") == "backbone"), st.backbone)
        for c in score.clusters:
            if c.f1 is not None and c.reprojection_error is not None:
                rows.append({"seed": seed, "cluster": c.cluster, "size": c.size, "purity": round(c.purity, 3),
                             "family": c.family, "reprojection_loss": c.reprojection_error, "f1": c.f1,
                             "views_disagreeing": c.views_disagreeing, "mirror_asymmetry": c.mirror_asymmetry,
                             "camera_source": sources.get(c.cluster), "backbone": used})  # fmt: skip
    return rows


def _with_agreement(
    rows: list[dict[str, Any]], threshold: float, good_f1: float, beta: float, limit: float | None = None
) -> dict[str, Any]:
    """Precision, recall, F-beta and mean F1 of the accepted shapes when the loss ``threshold`` is joined by
    the views' agreement check at ``limit`` (default: the settings' ``accept_max_disagreeing``;
    :func:`~miner_core.pipeline.mining.rejection_reason`)."""
    if limit is None:
        limit = float(Settings.model_fields["accept_max_disagreeing"].default)
    return {"accept_max_disagreeing": limit,
            **_detected(rows, threshold, good_f1, beta, limit, float("inf"), "with_agreement")}  # fmt: skip


def _with_symmetry(
    rows: list[dict[str, Any]], threshold: float, good_f1: float, beta: float, limit: float | None = None
) -> dict[str, Any]:
    """As :func:`_with_agreement`, for the loss ``threshold`` joined by the mirror-symmetry check at ``limit``
    (default: the settings' ``accept_max_asymmetry``) and the agreement check at the settings' default (the
    settings' whole rule when ``threshold`` is theirs)."""
    if limit is None:
        limit = float(Settings.model_fields["accept_max_asymmetry"].default)
    agree = float(Settings.model_fields["accept_max_disagreeing"].default)
    return {"accept_max_asymmetry": limit, **_detected(rows, threshold, good_f1, beta, agree, limit, "with_symmetry")}


def _detected(
    rows: list[dict[str, Any]], threshold: float, good_f1: float, beta: float, agree: float, asym: float, tag: str
) -> dict[str, Any]:
    """Precision, recall, F-beta and mean F1 of the shapes that :func:`~miner_core.pipeline.mining.rejection_reason`
    accepts at these limits, as detections of good shapes (F1 >= ``good_f1``), keyed ``<figure>_<tag>``. The
    symmetry check holds the rows whose ``camera_source`` is ``copart``
    (:func:`~miner_core.pipeline.mining.held_asymmetry`; rows from before it was recorded are taken as co-part)."""
    from miner_core.pipeline.mining import held_asymmetry, rejection_reason

    acc = np.array([rejection_reason(r["reprojection_loss"], r["views_disagreeing"], threshold, agree,
                                     held_asymmetry(r.get("mirror_asymmetry"), r.get("camera_source", "copart")),
                                     asym) is None for r in rows])  # fmt: skip
    f1 = np.array([r["f1"] for r in rows])
    p, r, f = detector_scores(acc, f1 >= good_f1, beta)
    return {f"precision_{tag}": p, f"recall_{tag}": r, f"f05_{tag}": f,
            f"mean_f1_accepted_{tag}": float(f1[acc].mean()) if acc.any() else None}  # fmt: skip


def threshold_suite(out_dir: Path = Path("benchmarks")) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        rows = threshold_rows(SEEDS, Path(tmp))
    losses = [r["reprojection_loss"] for r in rows]
    f1s = [r["f1"] for r in rows]
    choice = choose_accept_threshold(losses, f1s)
    x, good = np.asarray(losses), np.asarray(f1s) >= choice.good_f1
    p4, r4, f4 = accept_scores(x, good, PAPER_THRESHOLD, choice.beta)
    agreement = _with_agreement(rows, choice.threshold, choice.good_f1, choice.beta)
    symmetry = _with_symmetry(rows, choice.threshold, choice.good_f1, choice.beta)
    picture = plot_error_vs_f1(losses, f1s, out_dir / "threshold.png",
                               {"chosen": choice.threshold, "paper": PAPER_THRESHOLD})  # fmt: skip
    return {
        "summary": {
            "worlds": len(SEEDS),
            "backbone": ", ".join(sorted({r["backbone"] for r in rows})),
            "shapes": len(rows),
            "good_shapes": choice.n_good,
            "chosen_threshold": choice.threshold,
            "precision_at_chosen": choice.precision,
            "recall_at_chosen": choice.recall,
            "f05_at_chosen": choice.f_beta,
            "precision_at_0.4": p4,
            "recall_at_0.4": r4,
            "f05_at_0.4": f4,
            "mean_f1_accepted_at_chosen": float(np.mean(np.asarray(f1s)[x <= choice.threshold])),
            "mean_f1_all": float(np.mean(f1s)),
            **agreement,
            **symmetry,
            "peak_rss_mib": round(peak_rss_mib(), 1),
        },
        "choice": choice.to_json(),
        "picture": str(picture),
        "instances": rows,
    }
