"""How far one cluster's F1 moves with the order of float summation alone (issue 17, the held-out F1 target).

The speed bench (``benchmarks/speed.json``) compares the previous code (522bcec) and this one at 2 torch
threads on the held-out worlds 202 and 203 (six clusters): F1 0.7552 against 0.7398. Both trees are
deterministic at a fixed thread count (``repeat_differs`` is false everywhere), but a reduction's order
depends on how many threads share it. Here each tree runs the same clusters again at 1 thread, so each tree is
compared with itself: the change that summation order alone makes, the noise floor of the "within 0.01"
target. Writes ``benchmarks/profiles/f1-noise.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/f1_noise.py`` (about 10 minutes on 2 cores; nothing else running).
"""

import json
import pickle
import tempfile
import time
from pathlib import Path

import numpy as np

from miner_core.bench.common import geometry_instances, geometry_world, search_inputs
from miner_core.bench.speed import PREVIOUS_REVISION, _repo_root, _run_tree, child_input, previous_tree

HELD_OUT = (202, 203)
N_INSTANCES = 3  # as the speed bench

speed = json.loads(Path("benchmarks/speed.json").read_text())
two = {(r["world"], r["instance"]): r for r in speed["instances"]}
rows = []
t_start = time.perf_counter()
with tempfile.TemporaryDirectory() as tmp_name:
    tmp = Path(tmp_name)
    prev_root = previous_tree(PREVIOUS_REVISION, tmp / "previous")
    for seed in HELD_OUT:
        scene = geometry_world(tmp / f"world-{seed}", seed=seed)
        inputs = [{**search_inputs(scene, i), "instance": i.id, "device": "cpu"}
                  for i in geometry_instances(scene, N_INSTANCES)]  # fmt: skip
        pk = tmp / f"inputs-{seed}.pkl"
        pk.write_bytes(pickle.dumps([child_input(d) for d in inputs if "error" not in d]))
        prev = _run_tree(prev_root, pk, tmp / f"prev-{seed}.json", 1)
        now = _run_tree(_repo_root(), pk, tmp / f"now-{seed}.json", 1)
        for a, b in zip(prev, now, strict=True):
            r2 = two[(seed, a["instance"])]
            rows.append({"world": seed, "instance": a["instance"],
                         "f1_previous_2": r2["f1_previous"], "f1_previous_1": a["f1"],
                         "f1_2": r2["f1"], "f1_1": b["f1"],
                         "chosen_previous_1": a["chosen"], "chosen_1": b["chosen"]})  # fmt: skip


def mean(key: str) -> float:
    return round(float(np.mean([r[key] for r in rows])), 4)


summary = {
    "f1_previous_2_threads": mean("f1_previous_2"), "f1_previous_1_thread": mean("f1_previous_1"),
    "f1_2_threads": mean("f1_2"), "f1_1_thread": mean("f1_1"),
}  # fmt: skip
summary["previous_against_itself"] = round(summary["f1_previous_1_thread"] - summary["f1_previous_2_threads"], 4)
summary["this_against_itself"] = round(summary["f1_1_thread"] - summary["f1_2_threads"], 4)
summary["this_against_previous_2_threads"] = round(summary["f1_2_threads"] - summary["f1_previous_2_threads"], 4)
summary["this_against_previous_1_thread"] = round(summary["f1_1_thread"] - summary["f1_previous_1_thread"], 4)
out = {"when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "previous_revision": PREVIOUS_REVISION,
       "machine": speed["machine"], "seconds": round(time.perf_counter() - t_start, 1), "summary": summary,
       "rows": rows}  # fmt: skip
Path("benchmarks/profiles/f1-noise.json").write_text(json.dumps(out, indent=1))
lines = [
    "# One cluster's F1 and the order of float summation (issue 17)",
    "",
    f"{out['when']}, {speed['machine']['cpu']} ({speed['machine']['cpus']} CPUs), torch {speed['machine']['torch']}"
    f", no GPU. `benchmarks/profiles/f1_noise.py`: the speed bench's held-out clusters (worlds {HELD_OUT}, "
    f"{len(rows)} clusters), each tree at 1 torch thread here, at 2 from `benchmarks/speed.json`.",
    "",
    "| mean F1 | 2 threads | 1 thread |",
    "| --- | --- | --- |",
    f"| previous code ({PREVIOUS_REVISION}) | {summary['f1_previous_2_threads']} | {summary['f1_previous_1_thread']} |",
    f"| this code | {summary['f1_2_threads']} | {summary['f1_1_thread']} |",
    "",
    f"Each tree against itself (1 thread minus 2): previous {summary['previous_against_itself']:+}, "
    f"this {summary['this_against_itself']:+}. This code against the previous: "
    f"{summary['this_against_previous_2_threads']:+} at 2 threads, {summary['this_against_previous_1_thread']:+} "
    "at 1.",
    "",
    "| world | instance | previous, 2 threads | previous, 1 thread | this, 2 threads | this, 1 thread |",
    "| --- | --- | --- | --- | --- | --- |",
    *(f"| {r['world']} | {r['instance']} | {r['f1_previous_2']} | {r['f1_previous_1']} | {r['f1_2']} | {r['f1_1']} |"
      for r in rows),
]  # fmt: skip
Path("benchmarks/profiles/f1-noise.md").write_text("\n".join(lines) + "\n")
print("\n".join(lines))
