"""``shapeminer bench SUITE``: run a suite and write ``benchmarks/<suite>.json`` and ``<suite>.md``.

The suites are listed here, each as ``module:function``; a suite's module is imported only when it runs.
"""

from __future__ import annotations

import importlib
import json
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from miner_core.bench.common import machine_info
from miner_core.registry import Registry

Suite = Callable[[], dict[str, Any]]
SUITES: Registry[str] = Registry("benchmark suite")
for _name, _target in (
    ("synth", "miner_core.bench.synth:bench_synth"),
    ("metrics", "miner_core.bench.metrics:bench_metrics"),
    ("geometry", "miner_core.bench.geometry:bench_geometry"),
    ("perturbed", "miner_core.bench.perturbed:bench_perturbed"),
    ("speed", "miner_core.bench.speed:bench_speed"),
    ("features", "miner_core.bench.features:bench_features"),
    ("real", "miner_core.bench.real:bench_real"),
    ("threshold", "miner_core.bench.threshold:threshold_suite"),
    ("ladder", "miner_core.bench.ladder:bench_ladder"),
    ("acquire", "miner_core.bench.acquire:bench_acquire"),
    ("captions", "miner_core.bench.captions:bench_captions"),
    ("service", "miner_core.bench.service:bench_service"),
    ("lifecycle", "miner_core.bench.lifecycle:bench_lifecycle"),
    ("concurrency", "miner_core.bench.concurrency:bench_concurrency"),
):
    SUITES.register(_name)(_target)


def suite_function(suite: str) -> Suite:
    """The function of suite ``suite``; an unknown name raises with the valid names."""
    module, name = SUITES.get(suite).split(":")
    fn: Suite = getattr(importlib.import_module(module), name)
    return fn


def markdown(suite: str, result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [
        f"# Benchmark `{suite}`",
        "",
        f"{result['when']} on {m['cpu']} ({m['cpus']} CPUs, "
        f"{m['memory_gib']} GiB), GPU: {m.get('gpu') or 'none'}, torch {m.get('torch')}",
        "",
        "| figure | value | target |",
        "| --- | --- | --- |",
    ]
    targets = result.get("targets", {})
    for k, v in result["summary"].items():  # nested dicts print as "a: x, b: y"
        if isinstance(v, dict):
            val = ", ".join(f"{a}: {b:.4g}" if isinstance(b, float) else f"{a}: {b}" for a, b in v.items())
        else:
            val = f"{v:.4g}" if isinstance(v, float) else str(v)
        lines.append(f"| {k} | {val} | {targets.get(k, '')} |")
    if result.get("instances"):
        keys: list[str] = []  # the union of the rows' scalar fields, in first-seen order
        for r in result["instances"]:
            keys += [k for k, v in r.items() if k not in keys and not isinstance(v, dict | list)]
        lines += ["", "| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
        for r in result["instances"]:
            cells = (f"{r[k]:.4g}" if isinstance(r.get(k), float) else str(r.get(k, "")) for k in keys)
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run_suite(suite: str, out_dir: Path = Path("benchmarks"), json_path: Path | None = None) -> dict[str, Any]:
    """Run a suite and write ``<out_dir>/<suite>.json`` (or ``json_path``) and ``<out_dir>/<suite>.md``."""
    fn = suite_function(suite)
    t0 = time.perf_counter()
    result = fn()
    result = {
        "suite": suite,
        "when": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": machine_info(),
        "wall_seconds": round(time.perf_counter() - t0, 1),
        **result,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    jp = json_path or out_dir / f"{suite}.json"
    jp.write_text(json.dumps(result, indent=1))
    (out_dir / f"{suite}.md").write_text(markdown(suite, result))
    return result

