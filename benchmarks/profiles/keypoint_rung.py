"""Why the ladder's rung 3 (cameras from corrupted oracle keypoints) lands 29-57 degrees off where the geometry
bench's same start lands 13 degrees off (issue 16, a diagnosis; it changes no default).

For every instance of the ladder's worlds (seeds 501 and 502 at 96 and 128 px, 6 shapes x 10 views) and of the
geometry bench's world (seed 101, 12 views at 128 px), the rung's own start
(:func:`~miner_core.bench.common.search_inputs`: the oracle's part anchors projected, 2 px noise, 20 % drops,
5 % outliers; the views with 3 or more, the points seen twice or more) is followed up to the pose search's
choice, without the bundle adjustment:

* how many views and points survive, and how flat the kept anchors are (``flatness``: the smallest over the
  largest singular value of the centred 3D anchors; 0 for points on one plane, where the factorization cannot
  fix the rotations);
* the orthographic factorization's median rotation error (up to the depth reversal);
* for each depth-reversal twin: its keypoint cost, its level cameras' rotation error, and the rotation error
  and silhouette coherence after :func:`~miner_core.recon.coherence.select_poses`;
* which twin each rule keeps: the pipeline's (the higher coherence), the cheaper keypoint cost, and the
  better of the two by rotation error (an oracle).

Writes ``benchmarks/profiles/keypoint-rung.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/keypoint_rung.py`` (about 5 minutes on 2 cores).
"""

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from miner_core.bench.common import geometry_world, machine_info, search_inputs, write_profile
from miner_core.bench.ladder import LADDER_SEEDS, LADDER_SIZES, _rotation_error, ladder_world
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.coherence import select_poses

torch.set_num_threads(2)


def flatness(anchors: np.ndarray) -> float:
    """Smallest over largest singular value of the centred (N, 3) anchors."""
    s = np.linalg.svd(anchors - anchors.mean(0), compute_uv=False)
    return float(s[-1] / s[0])


def instance_row(scene: Any, inst: Any) -> dict[str, Any]:
    ims = scene.images_of(inst.id)
    R_gt = np.stack([scene.camera(i).R for i in ims])
    inp = search_inputs(scene, inst)
    anchors = np.array([p.anchor for p in inst.parts], dtype=np.float64)
    row: dict[str, Any] = {"instance": inst.id, "family": inst.family, "parts": len(inst.parts), "views": len(ims),
                           "views_kept": len(inp["keep"]), "points": int(inp["good_pts"].sum())}  # fmt: skip
    if "error" in inp:
        return {**row, "error": inp["error"]}
    keep, fact = inp["keep"], inp["fact"]
    kept_truth = [scene.camera(ims[k]) for k in keep]
    row["flatness"] = round(flatness(anchors[inp["good_pts"]]), 3)
    row["orthographic_deg"] = round(float(rotation_errors(fact.rotations(), R_gt[keep]).median_deg), 1)
    twins: dict[str, dict[str, float]] = {}
    for cost, tw in inp["twin_pairs"]:
        sel = select_poses(inp["masks"], tw, inp["W"], fact.inliers)
        twins["reversed" if tw.reflected else "direct"] = {
            "cost": round(float(cost), 1),
            "start_deg": round(_rotation_error(tw.cameras, kept_truth), 1),
            "selected_deg": round(_rotation_error(sel.cameras, kept_truth), 1),
            "coherence": round(sel.coherence_after, 4),
        }
    row["twins"] = twins
    names = list(twins)
    row["kept_by_coherence"] = max(names, key=lambda n: twins[n]["coherence"])
    row["kept_by_cost"] = min(names, key=lambda n: twins[n]["cost"])
    row["better"] = min(names, key=lambda n: twins[n]["selected_deg"])
    return row


def median(xs: list[float]) -> float | None:
    return round(float(np.median(xs)), 1) if xs else None


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ok = [r for r in rows if "twins" in r]
    flat = [r for r in ok if r["flatness"] < 0.2]
    out: dict[str, Any] = {"shapes": len(rows), "factorized": len(ok),
                           "orthographic_median_deg": median([r["orthographic_deg"] for r in ok])}  # fmt: skip
    for rule in ("kept_by_coherence", "kept_by_cost", "better"):
        out[f"{rule}_median_deg"] = median([r["twins"][r[rule]]["selected_deg"] for r in ok])
    out["coherence_keeps_the_better_twin"] = sum(r["kept_by_coherence"] == r["better"] for r in ok)
    out["cost_keeps_the_better_twin"] = sum(r["kept_by_cost"] == r["better"] for r in ok)
    out["flat_shapes"] = [f"{r['family']} {r['flatness']}" for r in flat]
    out["flat_better_median_deg"] = median([r["twins"][r["better"]]["selected_deg"] for r in flat])
    out["not_flat_better_median_deg"] = median([r["twins"][r["better"]]["selected_deg"] for r in ok if r not in flat])
    return out


def table(rows: list[dict[str, Any]]) -> list[str]:
    lines = ["| world | px | shape | views kept / points | flatness | orthographic | direct: cost, start, selected, "
             "coherence | reversed: the same | kept by coherence / cost / better |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in rows:
        head = f"| {r['world']} | {r['px']} | {r['instance']} {r['family']} ({r['parts']} parts) | "
        head += f"{r['views_kept']} of {r['views']} / {r['points']} | "
        if "twins" not in r:
            lines.append(head + f"failed: {r['error'][:60]} | | | | |")
            continue
        tw = [r["twins"].get(n) for n in ("direct", "reversed")]
        cells = [f"{t['cost']} px^2, {t['start_deg']}, {t['selected_deg']} deg, {t['coherence']}" if t else ""
                 for t in tw]  # fmt: skip
        lines.append(head + f"{r['flatness']} | {r['orthographic_deg']} deg | {cells[0]} | {cells[1]} | "
                     f"{r['kept_by_coherence']} / {r['kept_by_cost']} / {r['better']} |")  # fmt: skip
    return lines


def main() -> None:
    t0 = time.time()
    rows: list[dict[str, Any]] = []
    worlds: list[tuple[str, int]] = [(str(s), px) for s in LADDER_SEEDS for px in LADDER_SIZES] + [("101", 128)]
    with tempfile.TemporaryDirectory() as tmp:
        for seed, px in worlds:
            root = Path(tmp)
            scene = geometry_world(root, 101) if seed == "101" else ladder_world(root / f"w{seed}-{px}", int(seed), px)
            for inst in scene.truth.instances:
                rows.append({"world": seed, "px": px, **instance_row(scene, inst)})
                print(rows[-1], flush=True)
    sets = {"ladder 96 px": [r for r in rows if r["world"] != "101" and r["px"] == 96],
            "ladder 128 px": [r for r in rows if r["world"] != "101" and r["px"] == 128],
            "geometry world 101": [r for r in rows if r["world"] == "101"]}  # fmt: skip
    summaries = {k: summary(v) for k, v in sets.items()}
    res = {"machine": machine_info(), "seconds": round(time.time() - t0), "summary": summaries, "rows": rows}
    body = ["| set | figure | value |", "| --- | --- | --- |"]
    for name, s in summaries.items():
        body += [f"| {name} | {k} | {v} |" for k, v in s.items()]
    write_profile("keypoint-rung", res, "Rung 3 of the ladder: where cameras from corrupted oracle keypoints go wrong "
                  "(issue 16)", "method in its docstring; no bundle adjustment. Rotation errors are medians over a "
                  "shape's kept views, in degrees", [*body, "", *table(rows)])  # fmt: skip
    print(json.dumps(summaries, indent=1))


if __name__ == "__main__":
    main()
