"""Choosing ``SHAPEMINER_ACCEPT_MAX_DISAGREEING`` on the ladder's worlds (issue 16 part 2, the filter).

Reads ``benchmarks/ladder.json`` (held-out seeds 501 and 502 at 96 and 128 px, both backbones, every mined
cluster with its F1 against its majority instance, its reprojection loss and the share of its views that
disagree with the hull of the others under its cameras) and scores the acceptance rule
(:func:`miner_core.pipeline.mining.rejection_reason`) as a detector of good shapes (F1 >= 0.5, as the
threshold bench): the loss alone at the default threshold, then joined by the agreement check at each limit.
The limit of best F0.5 becomes the default.
The limit is chosen on seed 501 and reported on seed 502 (and the threshold bench's 201-203). Also the
rank correlation of each score with F1 over all of them. Writes ``benchmarks/profiles/agreement-choice.md``.
Run: ``.venv/bin/python benchmarks/profiles/agreement_choice.py``.
"""

import json
from pathlib import Path

import numpy as np
from scipy.stats import spearmanr

from miner_core.evaluation.run_scoring import detector_scores
from miner_core.pipeline.mining import rejection_reason
from miner_core.settings import Settings

GOOD_F1, BETA = 0.5, 0.5
LIMITS = (1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1, 0.0)
CHOOSE_SEEDS = (501,)

data = json.loads(Path("benchmarks/ladder.json").read_text())
rows = [c for c in data["clusters"] if c.get("f1") is not None and c.get("loss") is not None]
loss_limit = float(Settings.model_fields["accept_max_loss"].default)


def sweep(part: list[dict]) -> tuple[list[str], dict[float, tuple[float, float, float]]]:
    """Table lines and (precision, recall, F0.5) per limit over the clusters ``part``."""
    f1 = np.array([c["f1"] for c in part], dtype=float)
    good = f1 >= GOOD_F1
    out = [f"{len(part)} clusters with a shape, {int(good.sum())} good (F1 >= {GOOD_F1}).", "",
           "| accept_max_disagreeing | accepted | precision | recall | F0.5 | mean F1 accepted |",
           "| --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    scores = {}
    for lim in LIMITS:
        acc = np.array([rejection_reason(c["loss"], c.get("views_disagreeing"), loss_limit, lim) is None
                        for c in part], dtype=bool)  # fmt: skip
        p, r, f = detector_scores(acc, good, BETA)
        scores[lim] = (p, r, f)
        mean = f"{f1[acc].mean():.3f}" if acc.any() else "-"
        out.append(f"| {lim:g} | {int(acc.sum())} | {p:.3f} | {r:.3f} | {f:.3f} | {mean} |")
    return out, scores


choose = [c for c in rows if c["seed"] in CHOOSE_SEEDS]
report = [c for c in rows if c["seed"] not in CHOOSE_SEEDS]
chose_lines, chose = sweep(choose)
best = max(LIMITS, key=lambda lim: (round(chose[lim][2], 12), lim))  # ties keep the larger limit
report_lines, reported = sweep(report)
lines = [
    "# Choosing the view-agreement limit",
    "",
    f"`benchmarks/profiles/agreement_choice.py` on `benchmarks/ladder.json` ({data['machine']['cpu']}, "
    f"{data['when']}): the mined clusters of both backbones at {sorted({c['px'] for c in rows})} px; loss "
    f"threshold {loss_limit} (the default). Chosen on seed(s) {list(CHOOSE_SEEDS)}, reported on "
    f"{sorted({c['seed'] for c in report})}.",
    "",
    f"## Chosen on {list(CHOOSE_SEEDS)}",
    "",
    *chose_lines,
    "",
    f"Best F0.5: limit {best:g} (ties keep the larger limit: fewer shapes rejected at the same score).",
    "",
    f"## Reported on {sorted({c['seed'] for c in report})}",
    "",
    *report_lines,
    "",
    f"At the chosen {best:g}: precision {reported[best][0]:.3f}, recall {reported[best][1]:.3f}, F0.5 "
    f"{reported[best][2]:.3f}; the loss alone (limit 1): precision {reported[1.0][0]:.3f}, recall "
    f"{reported[1.0][1]:.3f}, F0.5 {reported[1.0][2]:.3f}.",
]
dis = [c.get("views_disagreeing") for c in rows]
measured = [(c["f1"], c["loss"], d, c["instances_shown"]) for c, d in zip(rows, dis, strict=True) if d is not None]
if len(measured) < 3:
    raise SystemExit("benchmarks/ladder.json records no view agreement: rerun `shapeminer bench --suite ladder`")
a = np.array(measured, dtype=float)
rho_loss = spearmanr(a[:, 0], a[:, 1]).statistic
rho_dis = spearmanr(a[:, 0], a[:, 2]).statistic
rho_inst = spearmanr(a[:, 3], a[:, 2]).statistic
lines += [
    "",
    f"Spearman rank correlation with F1: reprojection loss {rho_loss:.3f}, views disagreeing {rho_dis:.3f}; "
    f"views disagreeing with the number of instances a cluster shows: {rho_inst:.3f}.",
    "",
    "| seed | px | backbone | cluster | images | instances shown | purity | F1 | loss | views disagreeing |",
    "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
]
for c, d in sorted(zip(rows, dis, strict=True), key=lambda x: -x[0]["f1"]):
    dd = "-" if d is None else f"{d:.2f}"
    lines.append(f"| {c['seed']} | {c['px']} | {c['backbone']} | {c['cluster']} | {c['images']} | "
                 f"{c['instances_shown']} | {c['purity']} | {c['f1']:.3f} | {c['loss']:.4f} | {dd} |")  # fmt: skip
out = Path("benchmarks/profiles/agreement-choice.md")
out.write_text("\n".join(lines) + "\n")
print("\n".join(lines[: 2 * len(LIMITS) + 24]))
