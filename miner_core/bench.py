"""``shapeminer bench``: benchmark suites that write their figures to ``benchmarks/``.

Each suite returns a JSON-ready dict; :func:`write_report` adds the machine it ran on and writes
``benchmarks/<suite>.json`` and a short Markdown table ``benchmarks/<suite>.md``.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import tempfile
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from miner_core import __version__
from miner_core.mesh_io import load_mesh
from miner_core.metrics.shape import evaluate_shape
from miner_core.oracle import oracle_scene
from miner_core.registry import Registry
from miner_core.scene import load_scene
from miner_core.synthetic.checks import reprojection_check
from miner_core.synthetic.world import SynthConfig, generate_world

Suite = Callable[[], dict[str, Any]]
SUITES: Registry[Suite] = Registry("benchmark suite")


def machine_info() -> dict[str, Any]:
    """The machine a benchmark ran on: CPU model and count, memory, Python, numpy, torch, GPU if any."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    mem_gib = None
    try:
        mem_gib = round(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30, 1)
    except (ValueError, OSError):
        pass
    info: dict[str, Any] = {
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "memory_gib": mem_gib,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "platform": platform.platform(),
        "shapeminer": __version__,
    }
    try:
        import torch

        info["torch"] = torch.__version__
        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except ImportError:
        info["torch"] = None
    return info


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


@SUITES.register("synth")
def bench_synth() -> dict[str, Any]:
    """Speed of the synthetic world (300 images at 128 px, target <= 60 s) and camera consistency of the
    acceptance world (6 shapes x 5 views, seed 3), checked by ray casting."""
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        s = generate_world(SynthConfig(shapes=30, views=10, size=128, seed=0), Path(tmp) / "big")
        seconds = time.perf_counter() - t0
        generate_world(SynthConfig(shapes=6, views=5, size=128, seed=3), Path(tmp) / "acc")
        check = reprojection_check(load_scene(Path(tmp) / "acc"))
    return {
        "summary": {
            "images": s.n_images,
            "seconds_300_images_128px": round(seconds, 2),
            "images_per_second": round(s.n_images / seconds, 1),
            "reprojection_iou_median": check.median,
            "reprojection_iou_min": check.minimum,
            "peak_rss_mib": round(_peak_rss_mib(), 1),
        },
        "targets": {
            "seconds_300_images_128px": "<= 60",
            "reprojection_iou_median": ">= 0.95",
            "reprojection_iou_min": ">= 0.8",
        },
    }


@SUITES.register("metrics")
def bench_metrics() -> dict[str, Any]:
    """Shape metrics: time per evaluation with and without CPD alignment, F1 after undoing a random
    similarity, and the visual-hull oracle per family (8 views, 128 px)."""
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        generate_world(SynthConfig(shapes=7, views=8, size=128, seed=11), Path(tmp) / "w")
        scene = load_scene(Path(tmp) / "w")
        t0 = time.perf_counter()
        oracle = oracle_scene(scene)
        oracle_seconds = (time.perf_counter() - t0) / len(oracle)
        for o in oracle:
            gt = load_mesh(scene.path(scene.truth.instances[o.instance].mesh))
            moved: trimesh.Trimesh = gt.copy()
            T = np.eye(4)
            T[:3, :3] = Rotation.random(random_state=o.instance).as_matrix() * (0.6 + 0.2 * o.instance)
            T[:3, 3] = [0.5, -1.0, 2.0]
            moved.apply_transform(T)
            t1 = time.perf_counter()
            al = evaluate_shape(moved, gt, align=True)
            t_align = time.perf_counter() - t1
            t1 = time.perf_counter()
            evaluate_shape(gt, gt, align=False)
            t_plain = time.perf_counter() - t1
            rows.append(
                {
                    "instance": o.instance,
                    "family": o.family,
                    "oracle_f1": o.metrics.f1,
                    "oracle_cd": o.metrics.cd,
                    "copy_f1_after_alignment": al.f1,
                    "copy_cd_after_alignment": al.cd,
                    "seconds_align": round(t_align, 2),
                    "seconds_no_align": round(t_plain, 3),
                }
            )
    return {
        "summary": {
            "oracle_f1_mean": float(np.mean([r["oracle_f1"] for r in rows])),
            "copy_f1_after_alignment_min": float(np.min([r["copy_f1_after_alignment"] for r in rows])),
            "seconds_align_mean": float(np.mean([r["seconds_align"] for r in rows])),
            "seconds_no_align_mean": float(np.mean([r["seconds_no_align"] for r in rows])),
            "oracle_seconds_per_instance": round(oracle_seconds, 2),
            "peak_rss_mib": round(_peak_rss_mib(), 1),
        },
        "instances": rows,
    }


def _markdown(suite: str, result: dict[str, Any]) -> str:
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
    for k, v in result["summary"].items():
        val = f"{v:.4g}" if isinstance(v, float) else str(v)
        lines.append(f"| {k} | {val} | {targets.get(k, '')} |")
    if result.get("instances"):
        keys = [k for k in result["instances"][0] if not isinstance(result["instances"][0][k], dict | list)]
        lines += ["", "| " + " | ".join(keys) + " |", "|" + " --- |" * len(keys)]
        for r in result["instances"]:
            lines.append(
                "| " + " | ".join(f"{r[k]:.4g}" if isinstance(r[k], float) else str(r[k]) for k in keys) + " |"
            )
    return "\n".join(lines) + "\n"


def run_suite(suite: str, out_dir: Path = Path("benchmarks"), json_path: Path | None = None) -> dict[str, Any]:
    """Run a suite and write ``<out_dir>/<suite>.json`` (or ``json_path``) and ``<out_dir>/<suite>.md``."""
    fn = SUITES.get(suite)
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
    (out_dir / f"{suite}.md").write_text(_markdown(suite, result))
    return result
