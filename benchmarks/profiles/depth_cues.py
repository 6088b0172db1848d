"""How well does a silhouette tell each view's depth? (issue 16, a diagnosis; it changes no default)

``vote_rung.py`` found that silhouette anneals reach 0.77 of the oracle hull with the truth's translations and
0.56 with those read from the silhouettes (``consensus_anneal.silhouette_translations``), and with one half of
each (``TRANSLATIONS=silhouette-centre`` / ``silhouette-depth``) that the depth costs more than the centre.
A pinhole images an object of one size at a height proportional to its focal over its depth, and the worlds'
cameras differ in focal (fields of view over 30-55 degrees, each at a distance that frames the object), so
the box's height alone says little of the depth. Per true cluster, the relative depth error (the median
absolute log ratio of each view's depth over the views' median, against the truth's; in percent) of:

* ``box height``: depth proportional to 1 / the silhouette box's height (the profiles' reading until now);
* ``focal / box height``: proportional to each camera's focal over it (the true intrinsics, as the anneals are
  given them);
* ``one depth``: every view at the same depth (how much the true depths vary).

Every true cluster of the ladder-configured worlds 601, 602, 701 and 702 at 96 px (not the ladder's), the
world's masks. Writes ``benchmarks/profiles/depth-cues.md`` and ``.json``.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/depth_cues.py``.
"""

import time
from typing import Any

import numpy as np
from coherence_anneal import true_clusters
from consensus_anneal import silhouette_translations
from translation_rung import centre_errors

from miner_core.bench.common import machine_info, write_profile

SEEDS = (601, 602, 701, 702)
SIZE = 96
CUES = ("box height", "focal / box height", "one depth")


def main() -> None:
    t0 = time.perf_counter()
    rows: list[dict[str, Any]] = []
    for seed in SEEDS:
        for inst, truth, masks in true_clusters(seed, SIZE):
            zt = np.array([g.t[2] for g in truth])
            spread = round(100 * float(np.median(np.abs(np.log(zt / np.median(zt))))), 1)
            rows.append({"seed": seed, "instance": inst.id, "family": inst.family, "texture": inst.texture_mode,
                         "box height": centre_errors(silhouette_translations(truth, masks), truth, masks)["depth_pct"],
                         "focal / box height": centre_errors(silhouette_translations(truth, masks, focal=True),
                                                             truth, masks)["depth_pct"],
                         "one depth": spread})  # fmt: skip
    summary = {f"{c} median": float(np.median([r[c] for r in rows])) for c in CUES}
    summary |= {f"{c} mean": round(float(np.mean([r[c] for r in rows])), 2) for c in CUES}
    summary["focal / box height beats box height"] = sum(r["focal / box height"] < r["box height"] for r in rows)
    summary["clusters"] = len(rows)
    res = {"machine": machine_info(), "seconds": round(time.perf_counter() - t0), "summary": summary, "rows": rows}
    body = ["| figure | value |", "| --- | --- |", *[f"| {k} | {v:g} |" for k, v in summary.items()], "",
            "Per cluster, the relative depth error (%) of each reading.", "",
            "| world | cluster | " + " | ".join(CUES) + " |", "| --- | --- | " + " | ".join("---" for _ in CUES) + " |",
            *[f"| {r['seed']} | {r['instance']} {r['family']} ({r['texture']}) | "
              + " | ".join(f"{r[c]:.1f}" for c in CUES) + " |" for r in rows]]  # fmt: skip
    write_profile("depth-cues", res, "How well a silhouette tells each view's depth (issue 16)",
                  f"method in its docstring; the true clusters of worlds {', '.join(map(str, SEEDS))} at {SIZE} px",
                  body, "OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profiles/depth_cues.py")  # fmt: skip
    print(summary)


if __name__ == "__main__":
    main()
