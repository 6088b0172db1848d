"""How rigid are the ladder's keypoints under the true cameras? (issue 16: "verify keypoint quality")

On the ladder's worlds (seeds 501 and 502 at 96 and 128 px; :func:`miner_core.bench.ladder.ladder_world`), for
each true cluster, the keypoints that rungs 3 and 4 start from: the corrupted oracle keypoints of rung 3
(:func:`miner_core.bench.common.search_inputs`) and the co-part keypoints of each backbone (rung 4, read as
``reconstruct`` reads them, working frame and the factorization's inliers). Each track seen in 3 or more views
is triangulated (linear DLT) and reprojected, once from the TRUE cameras and once from the keypoint start's
level cameras (the cheaper depth-reversal twin, as ``initialise_cameras(prior="upright")`` gives it), and the
median of the tracks' median residuals is reported with the start's median rotation error (robust alignment,
no reflection). A rigid 3D point gives about a pixel under the true cameras; a track that the true cameras
cannot explain within a few pixels is not one point of the object. Nothing is chosen here.
Writes ``benchmarks/profiles/keypoint-consistency.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/keypoint_consistency.py`` (about 17 minutes on 2 cores).
"""

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from miner_core.bench.common import machine_info, search_inputs
from miner_core.bench.ladder import LADDER_BACKBONES, LADDER_SEEDS, LADDER_SIZES, _cluster_folder, ladder_world
from miner_core.bench.real import track_residuals
from miner_core.features.backbones import resolve_backbone
from miner_core.geometry.cameras import Camera
from miner_core.geometry.upright import cheapest_twin
from miner_core.metrics.cameras import rotation_errors
from miner_core.recon.cluster_reconstruction import read_cluster, start_from_keypoints, working_frame
from miner_core.recon.optimize import ReconConfig
from miner_core.settings import get_settings

torch.set_num_threads(2)


def points_of(W: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """(F, P, 2) keypoints of a (2F, P) measurement matrix, NaN where the factorization did not keep them."""
    pts = W.reshape(-1, 2, W.shape[1]).transpose(0, 2, 1).copy()
    pts[~inliers] = np.nan
    return pts


def consistency(pts: np.ndarray, truth: list[Camera], start: list[Camera]) -> dict[str, Any]:
    """Residuals under the true and the start's cameras, and the start's rotation error."""
    med = {}
    for name, cams in (("truth", truth), ("start", start)):
        rows = track_residuals(pts, cams)
        med[name] = float(np.median([r["median_px"] for r in rows])) if rows else None
    err = rotation_errors(np.stack([c.R for c in start]), np.stack([c.R for c in truth]), allow_reflection=False,
                          robust=True)  # fmt: skip
    return {"residual_truth_px": med["truth"], "residual_start_px": med["start"],
            "rotation_error_start_deg": err.median_deg,
            "observations": int(np.isfinite(pts[..., 0]).sum())}  # fmt: skip


def oracle_row(scene: Any, inst: Any) -> dict[str, Any]:
    """Rung 3's start: the corrupted oracle keypoints of the kept views."""
    inp = search_inputs(scene, inst)
    if "error" in inp:
        return {"error": inp["error"]}
    ims = scene.images_of(inst.id)
    truth = [scene.camera(ims[k]) for k in inp["keep"]]
    start = cheapest_twin(inp["twin_pairs"]).cameras
    return consistency(points_of(inp["W"], inp["inliers"]), truth, start)


def copart_start(scene: Any, inst: Any, backbone: Any, folder: Path) -> tuple[Any, Any, Any, list[Any]]:
    """The true cluster's images linked under ``folder``, read as ``reconstruct`` reads them (co-part keypoints
    of ``backbone``, working frame, both level twins): ``(inputs, frame, start, images)``, ``images`` the
    world's image records in the order of ``inputs.stems``. Raises what ``reconstruct`` raises for a cluster
    with too few keypoints."""
    ims = scene.images_of(inst.id)
    images = _cluster_folder(scene, [Path(i.file).name for i in ims], folder)
    inputs = read_cluster(images, folder / "masks", None, None, backbone, "copart")
    frame = working_frame(inputs, 160)
    st = start_from_keypoints(inputs, frame, ReconConfig(), 5.0, "upright", True, [])
    assert st.twins is not None and st.W is not None and st.fact is not None and st.keypoint_twin is not None
    if frame.width != scene.size:
        raise RuntimeError("the working frame must be the world's pixels for the true cameras to apply")
    by_stem = {Path(i.file).stem: i for i in ims}
    return inputs, frame, st, [by_stem[s] for s in inputs.stems]


def copart_row(scene: Any, inst: Any, backbone: Any, folder: Path) -> dict[str, Any]:
    """Rung 4's start: the backbone's co-part keypoints of the true cluster (the images linked under ``folder``)."""
    try:
        _, _, st, ims = copart_start(scene, inst, backbone, folder)
    except Exception as e:  # a cluster without enough keypoints: recorded, as the ladder does
        return {"error": str(e)}
    truth = [scene.camera(i) for i in ims]
    return consistency(points_of(st.W, st.fact.inliers), truth, st.keypoint_twin.cameras)


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for src in sorted({r["source"] for r in rows}):
        for px in LADDER_SIZES:
            sel = [r for r in rows if r["source"] == src and r["px"] == px and "error" not in r]
            out[f"{src} @{px}px"] = {
                "clusters": len(sel),
                "failed": len([r for r in rows if r["source"] == src and r["px"] == px and "error" in r]),
                **{k: round(float(np.median([r[k] for r in sel if r[k] is not None])), 2) for k in
                   ("residual_truth_px", "residual_start_px", "rotation_error_start_deg")},
            } if sel else {"clusters": 0}  # fmt: skip
    return out


def main() -> None:
    st = get_settings()
    backbones = {b: resolve_backbone(b, None, st.weights_dir, "cpu", strict=True).backbone for b in LADDER_BACKBONES}
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        for size in LADDER_SIZES:
            for seed in LADDER_SEEDS:
                scene = ladder_world(tmp / f"w-{seed}-{size}", seed, size)
                for inst in scene.truth.instances:
                    base = {"seed": seed, "px": size, "instance": inst.id, "family": inst.family}
                    rows.append({**base, "source": "oracle_keypoints", **oracle_row(scene, inst)})
                    for b, bb in backbones.items():
                        folder = tmp / f"c-{seed}-{size}-{inst.id}-{b}"
                        rows.append({**base, "source": f"copart:{b}", **copart_row(scene, inst, bb, folder)})
                    print(*rows[-1 - len(backbones) :], sep="\n", flush=True)
    summary = summarise(rows)
    info = machine_info()
    out = {"machine": info, "wall_seconds": round(time.perf_counter() - t0, 1), "summary": summary, "rows": rows}
    Path("benchmarks/profiles/keypoint-consistency.json").write_text(json.dumps(out, indent=1))
    lines = [
        "# How rigid are the ladder's keypoints under the true cameras? (issue 16)", "",
        f"{time.strftime('%Y-%m-%d')} on {info['cpu']} ({info['cpus']} CPUs), torch {info['torch']}, no GPU. Command: "
        "`.venv/bin/python benchmarks/profiles/keypoint_consistency.py` (method in its docstring; the ladder's "
        "worlds 501 and 502, 6 true clusters of 10 views each).", "",
        "| keypoints | px | clusters (failed) | residual under the true cameras, median (px) | "
        "residual under the start's cameras (px) | the start's rotation error, median (deg) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]  # fmt: skip
    for key, s in summary.items():
        src, px = key.split(" @")
        if s["clusters"]:
            lines.append(f"| {src} | {px[:-2]} | {s['clusters']} ({s['failed']}) | {s['residual_truth_px']} | "
                         f"{s['residual_start_px']} | {s['rotation_error_start_deg']} |")  # fmt: skip
    Path("benchmarks/profiles/keypoint-consistency.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
