"""The acceptance rule chosen on fresh worlds, then scored on the held-out ones (issue 16)

The mining run's rule has two limits, chosen apart on different worlds: the loss limit
(``SHAPEMINER_ACCEPT_MAX_LOSS``) by the threshold bench, the mirror-symmetry limit
(``SHAPEMINER_ACCEPT_MAX_ASYMMETRY``) on worlds 601 and 602 from stand-in keypoints (rung 4, not the
pipeline). On the held-out sets the two disagree: on worlds 201-203 the loss alone meets the filter target
and the symmetry check costs most of its recall; on 501 and 502 the loss alone is at precision 0.50. Choosing
between them on those sets would tune on them. Here both limits are chosen together on fresh worlds (seeds
811 and 812, which no test, bench, demo or earlier choice uses; the ladder's kind of world at 96 and 128 px,
mined by the full pipeline as ``mirror_filter_heldout.py`` mines 501 and 502: the default DINOv2-initialised
backbone, the world's masks, every shape kept): every pair of cuts (the loss limit midway between two mined
losses or off, the asymmetry limit midway between two mined asymmetries or off) is scored as a detector of
shapes with F1 >= 0.5 (:func:`~miner_core.bench.ladder.filter_figures`), and the pair of best F0.5 is kept
(the rule that chose each limit alone; ties keep the larger limits). Set before the run: the chosen pair
becomes the settings' defaults unless it accepts the same shapes of the fresh worlds as the defaults do
(then no sample tells the two apart, and the defaults stay). Amended after the 2026-12-22 run, which chose
both limits off: a pair that accepts every shape is no filter (on 811/812 neither signal ranks the shapes:
Spearman +0.02 and +0.01 with F1), so the defaults stay; the catalogue would rather miss a shape than hold a
wrong one, and the defaults keep precision >= 0.8 on every set here. Then that pair, the settings' defaults and
the loss alone at the default limit are scored, without mining again, on the held-out shapes already
measured with the same code: worlds 501/502 with the world's masks (``mirror-filter-heldout.json``) and with
computed masks (``computed-masks-heldout.json``), and worlds 201-203 (``benchmarks/threshold.json``; no oracle
hull there, so no ratio). One torch thread per world, the two worlds in two processes. Writes
``benchmarks/profiles/filter-rule-fresh.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/filter_rule_fresh.py`` (``--summary-only`` rescores the committed
``.json``).
"""

import itertools
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any

from computed_masks_heldout import best_shapes  # the sibling profiles: run from this folder's scripts
from mirror_filter_heldout import SIZES, keyed_by_size, world_rows

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import filter_figures
from miner_core.settings import Settings

SEEDS = (811, 812)
NAME = "filter-rule-fresh"
PROFILES = Path("benchmarks/profiles")
INF = float("inf")
FRESH = "811/812 (chosen on)"


def _cuts(values: list[float]) -> list[float]:
    """Midway between neighbouring distinct values, and off (infinity): a limit never sits on a sample."""
    xs = sorted(set(values))
    return [(a + b) / 2 for a, b in itertools.pairwise(xs)] + [INF]


def choose(rows: list[dict[str, Any]], oracle: dict[tuple[Any, Any], float]) -> dict[str, Any]:
    """The (loss limit, asymmetry limit) of best F0.5 over ``rows``, ties to the larger limits."""
    scored = [c for c in rows if c.get("f1") is not None and c.get("instance") is not None]
    losses = _cuts([c["loss"] for c in scored])
    asym = _cuts([c["mirror_asymmetry"] for c in scored if c.get("mirror_asymmetry") is not None])
    best: tuple[float, float, float] | None = None
    for lim_loss, lim_asym in itertools.product(losses, asym):
        f = filter_figures(rows, oracle, lim_asym, max_loss=lim_loss)["f05"]
        if best is None or (f, lim_loss, lim_asym) >= best:
            best = (f, lim_loss, lim_asym)
    loss_alone = max((filter_figures(rows, oracle, INF, max_loss=t)["f05"], t) for t in losses)
    assert best is not None
    return {"accept_max_loss": best[1], "accept_max_asymmetry": best[2], "f05": best[0],
            "loss_alone": {"accept_max_loss": loss_alone[1], "f05": loss_alone[0]},
            "pairs": len(losses) * len(asym)}  # fmt: skip


def heldout() -> dict[str, tuple[list[Any], dict[Any, float]]]:
    """The held-out shapes, as the committed figures of the same code recorded them."""
    out = {}
    for name, stem in (("501/502, world masks", "mirror-filter-heldout"),
                       ("501/502, computed masks", "computed-masks-heldout")):  # fmt: skip
        d = json.loads((PROFILES / f"{stem}.json").read_text())
        out[name] = keyed_by_size(d["clusters"], d["oracle"])
    t = json.loads(Path("benchmarks/threshold.json").read_text())["instances"]
    # one instance per mined shape (the threshold bench scores each against its majority instance; no oracle)
    out["201-203, world masks"] = ([{**r, "loss": r["reprojection_loss"], "instance": r["cluster"]} for r in t], {})
    return out


def _spearman(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Spearman's rank correlation of the shapes' F1 with their loss and with their asymmetry (a useful
    filter signal is clearly negative: the lower, the better the shape), and with their cluster's purity (the
    truth, which no filter sees: how much over-merging sets the F1)."""
    from scipy.stats import spearmanr

    r = [c for c in rows if c.get("f1") is not None and c.get("instance") is not None]
    f1 = [c["f1"] for c in r]
    asym = [c for c in r if c.get("mirror_asymmetry") is not None]
    by_asym = spearmanr([c["mirror_asymmetry"] for c in asym], [c["f1"] for c in asym])[0]
    return {"loss": float(spearmanr([c["loss"] for c in r], f1)[0]), "asymmetry": float(by_asym),
            "purity": float(spearmanr([c["purity"] for c in r], f1)[0])}  # fmt: skip


def summarise(rows: list[dict[str, Any]], oracle: dict[str, dict[str, float]]) -> dict[str, Any]:
    fresh, orc = keyed_by_size(rows, oracle)
    pick = choose(fresh, orc)
    default = {k: float(Settings.model_fields[k].default) for k in ("accept_max_loss", "accept_max_asymmetry")}
    rules = {"defaults (loss + symmetry)": (default["accept_max_loss"], default["accept_max_asymmetry"]),
             "loss alone, default limit": (default["accept_max_loss"], INF),
             "chosen on 811/812": (pick["accept_max_loss"], pick["accept_max_asymmetry"]),
             "loss alone, chosen on 811/812": (pick["loss_alone"]["accept_max_loss"], INF)}  # fmt: skip
    sets = {FRESH: (fresh, orc), **heldout()}
    # the two world-mask held-out sets pooled, their seeds tagged with the set (the ratio only where each
    # accepted shape has its oracle: the threshold bench's worlds have none)
    pool = [n for n in sets if n.endswith("world masks")]
    sets["held out pooled (world masks)"] = (
        [{**c, "seed": (n, c["seed"])} for n in pool for c in sets[n][0]],
        {((n, s), i): v for n in pool for (s, i), v in sets[n][1].items()},
    )
    ranks = {name: _spearman(cl) for name, (cl, _) in sets.items()}
    table = {f"{rule} | {name}": filter_figures(cl, o, lim_asym, max_loss=lim_loss)
             for rule, (lim_loss, lim_asym) in rules.items() for name, (cl, o) in sets.items()}  # fmt: skip
    # the same accepted shapes on the fresh worlds (the same count, precision, recall and mean F1)
    keys = ("accepted", "precision", "recall", "mean_f1_accepted")
    now, chosen = table[f"defaults (loss + symmetry) | {FRESH}"], table[f"chosen on 811/812 | {FRESH}"]
    pick["same_as_defaults"] = all(now[k] == chosen[k] for k in keys)
    return {"choice": pick, "rules": {k: list(v) for k, v in rules.items()}, "table": table, "spearman": ranks,
            "best_shapes": {**best_shapes(fresh, orc), "instances": 6 * len(SEEDS) * len(SIZES)}}  # fmt: skip


def body(res: dict[str, Any]) -> list[str]:
    def f(x: Any) -> str:
        return "-" if x is None else ("off" if x == INF else f"{x:.3f}")

    def lim(x: float) -> str:
        return "off" if x == INF else f"{x:.4f}"

    s = res["summary"]
    ch = s["choice"]
    lines = [f"Chosen on worlds {SEEDS[0]} and {SEEDS[1]} ({len(res['clusters'])} mined clusters, {ch['pairs']} "
             f"pairs of cuts): loss limit {lim(ch['accept_max_loss'])}, asymmetry limit "
             f"{lim(ch['accept_max_asymmetry'])} (F0.5 {f(ch['f05'])}); the loss alone: limit "
             f"{lim(ch['loss_alone']['accept_max_loss'])} (F0.5 {f(ch['loss_alone']['f05'])}). The chosen pair accepts "
             f"{'the same' if ch['same_as_defaults'] else 'not the same'} shapes of these worlds as the defaults.", "",
             "| rule (loss limit, asymmetry limit) | shapes | accepted | precision | recall | F0.5 | mean F1 accepted "
             "| accepted / oracle hull |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    if s["table"][f"chosen on 811/812 | {FRESH}"]["accepted"] == s["table"][f"chosen on 811/812 | {FRESH}"]["shapes"]:
        lines[0] += (" It accepts every shape, so it is no filter: the defaults stay (the docstring's amended "
                     "rule).")  # fmt: skip
    ranks = ["", "Spearman's rank correlation of the shapes' F1 with each signal (a filter needs it clearly below 0):",
             "", "| shapes of | with the loss | with the asymmetry | with the cluster's purity (truth) |",
             "| --- | --- | --- | --- |",
             *(f"| {n} | {v['loss']:+.2f} | {v['asymmetry']:+.2f} | {v['purity']:+.2f} |"
               for n, v in s["spearman"].items())]  # fmt: skip
    for key, v in s["table"].items():
        rule, name = key.split(" | ")
        limits = s["rules"][rule]
        lines.append(f"| {rule} ({lim(limits[0])}, {lim(limits[1])}), {name} | {v['shapes']} | {v['accepted']} | "
                     f"{f(v['precision'])} | {f(v['recall'])} | {f(v['f05'])} | {f(v['mean_f1_accepted'])} | "
                     f"{f(v['accepted_ratio_to_oracle'])} |")  # fmt: skip
    b = s["best_shapes"]
    lines += [*ranks, "", f"Each instance's best shape on {FRESH.split()[0]}: {b['instances_with_shape']} of "
              f"{b['instances']} instances have one, mean F1 {f(b['mean_best_f1'])}, "
              f"{f(b['best_ratio_to_oracle'])} of the oracle hull's (the mean of each instance's ratio)."]  # fmt: skip
    lines += ["", f"Every mined cluster of worlds {SEEDS[0]} and {SEEDS[1]} with a shape:", "",
              "| world | px | cluster | images | purity | F1 | loss | asymmetry | cameras from |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for c in res["clusters"]:
        if c.get("f1") is not None:
            lines.append(f"| {c['seed']} | {c['px']} | {c['cluster']} | {c['images']} | {c['purity']} | {c['f1']:.3f} "
                         f"| {c['loss']:.4f} | {f(c['mirror_asymmetry'])} | {c.get('camera_source')} |")  # fmt: skip
    return lines


def main() -> None:
    if "--summary-only" in sys.argv:
        res = json.loads((PROFILES / f"{NAME}.json").read_text())
    else:
        t0 = time.perf_counter()
        with mp.get_context("spawn").Pool(len(SEEDS)) as pool:
            got = pool.map(world_rows, SEEDS)
        res = {"machine": machine_info(), "seconds": round(time.perf_counter() - t0),
               "oracle": {str(s): g["oracle"] for s, g in zip(SEEDS, got, strict=True)},
               "clusters": [c for g in got for c in g["clusters"]]}  # fmt: skip
    res["summary"] = summarise(res["clusters"], res["oracle"])
    md = write_profile(NAME, res, "The acceptance rule chosen on fresh worlds, scored on the held-out ones (issue 16)",
                       f"method in its docstring; worlds {SEEDS[0]} and {SEEDS[1]} at {SIZES[0]} and {SIZES[1]} px",
                       body(res))  # fmt: skip
    print(md)


if __name__ == "__main__":
    main()
