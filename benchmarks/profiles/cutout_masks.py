"""Cut-outs as their own masks: mining a folder of transparent-background images with their alpha as the
masks, against the same images with masks computed by the default method (u2net), and against the original
photographs (clutter behind the object) with computed masks.

A user who hands in product cut-outs or a renderer's RGBA output has exact silhouettes in the files; before
``SHAPEMINER_CUTOUT_MASKS`` the alpha was composited on white and a mask model ran on the result. The world is
the ladder's kind (:func:`~miner_core.bench.ladder.ladder_world`: 6 shapes x 10 views, mixed textures, 15 %
occluders, 10 % watermarks, 5 % junk) at 96 px, seed 701, which no default was chosen on. Its cut-out copy
keeps every image's pixels with the world's mask (the visible object, after occluders) as the alpha; a junk
image's empty mask makes it fully transparent. Three runs of the full pipeline (``mine_sequential``, the
default DINOv2-initialised backbone):

* ``cutout``: the cut-outs, masks from their alpha (the default);
* ``cutout, u2net``: the same files with ``cutout_masks`` off, so u2net masks the white composite;
* ``photos, u2net``: the world's original JPEGs (clutter behind the object), u2net masks.

Reported per run: the masks stage's seconds and its counts by source (from the run's ``runs.stages``), the
masks' IoU with the world's (per image, the median and the lowest decile, over the images of an instance),
the clusters, their purity, and each mined shape's F1@0.05 against its majority instance (the ladder's
scoring); the mean F1 over the instances as the ladder's rung 5 counts it (each instance's best cluster).
Writes ``benchmarks/profiles/cutout-masks.md`` and ``.json``.
Run: ``.venv/bin/python benchmarks/profiles/cutout_masks.py`` (``--summary-only`` rewrites the tables from the
committed ``.json``).
"""

import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from miner_core.bench.common import machine_info, write_profile
from miner_core.bench.ladder import ladder_world
from miner_core.io.images import list_images, read_mask
from miner_core.metrics.cameras import silhouette_iou
from miner_core.synthetic.scene import Scene, load_scene

SEED, SIZE = 701, 96


def cutout_world(scene: Scene, dest: Path) -> Scene:
    """A copy of ``scene`` whose images are RGBA PNGs, alpha = the world's mask (255 object, 0 elsewhere)."""
    shutil.copytree(scene.root, dest, ignore=shutil.ignore_patterns("*.jpg", "truth.json"))
    truth = json.loads((scene.root / "truth.json").read_text())
    for im in truth["images"]:
        rgb = np.asarray(Image.open(scene.root / im["file"]).convert("RGB"))
        alpha = read_mask(scene.root / im["mask"]).astype(np.uint8) * 255
        im["file"] = str(Path(im["file"]).with_suffix(".png"))
        Image.fromarray(np.dstack([rgb, alpha]), "RGBA").save(dest / im["file"])
    (dest / "truth.json").write_text(json.dumps(truth, indent=1))
    return load_scene(dest)


def mask_ious(scene: Scene, masks_dir: Path) -> list[float]:
    """IoU with the world's mask of each object image's mask in ``masks_dir`` (a missing one counts as empty);
    junk images, whose true mask is empty, have no object to compare with and are left out."""
    out = []
    for p in list_images(scene.root / "images"):
        truth = read_mask(scene.root / "masks" / f"{p.stem}.png")
        if not truth.any():
            continue
        got = masks_dir / f"{p.stem}.png"
        out.append(silhouette_iou(read_mask(got) if got.is_file() else np.zeros_like(truth), truth))
    return out


def mine(scene: Scene, name: str, tmp: Path, cutouts: bool) -> dict[str, Any]:
    """Mine ``scene``'s images with computed masks (or cut-outs); the run's figures."""
    from miner_core.bench.ladder import mined_rungs
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.models import Run
    from miner_core.settings import Settings, get_settings

    st = Settings(data_dir=tmp / f"data-{name}", database_url=f"sqlite:///{tmp}/cat-{name}.db",
                  store_url=f"file://{tmp}/store-{name}", weights_dir=get_settings().weights_dir,
                  accept_max_loss=1e9, seed=0, cutout_masks=cutouts)  # fmt: skip
    t0 = time.perf_counter()
    per, clusters = mined_rungs(scene, st, f"cutout-{name}", tmp, None)
    seconds = time.perf_counter() - t0
    from sqlalchemy import select

    with open_catalogue(st.database_url)() as s:
        stages = dict(s.scalars(select(Run).where(Run.name == f"cutout-{name}")).one().stages)
    ious = mask_ious(scene, st.data_dir / "runs" / f"cutout-{name}" / "masks")
    f1s = [r["f1"] for r in per.values()]
    return {"run": name, "seconds": round(seconds, 1), "masks_stage": stages.get("masks", {}),
            "mask_iou_median": round(float(np.median(ious)), 4),
            "mask_iou_p10": round(float(np.percentile(ious, 10)), 4),
            "clusters": len(clusters),
            "mean_purity": round(float(np.mean([c["purity"] for c in clusters])), 3) if clusters else None,
            "instances_with_shape": len(per), "mean_f1": round(float(np.mean(f1s)), 4) if f1s else None,
            "f1_by_instance": {str(k): round(v["f1"], 4) for k, v in sorted(per.items())},
            "cluster_rows": [{k: v for k, v in c.items() if k != "unexplained"} for c in clusters]}  # fmt: skip


def main() -> None:
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        photos = ladder_world(tmp / "world", SEED, SIZE)
        cut = cutout_world(photos, tmp / "cutout-world")
        runs = []
        for name, scene, cutouts in (("cutout", cut, True), ("cutout, u2net", cut, False),
                                     ("photos, u2net", photos, True)):  # fmt: skip
            runs.append(mine(scene, name.replace(", ", "-"), tmp, cutouts))
            runs[-1]["run"] = name
            print(f"{name}: {runs[-1]['mean_f1']} in {runs[-1]['seconds']} s", flush=True)
    res = {"seed": SEED, "px": SIZE, "runs": runs, "machine": machine_info(),
           "seconds": round(time.perf_counter() - t0)}  # fmt: skip
    write(res)


def write(res: dict[str, Any]) -> None:
    runs = res["runs"]
    body = ["| run | masks stage (s) | from alpha / computed | mask IoU median (p10) | clusters | mean purity | "
            "shapes mined | their mean F1 | instances with a shape | mean F1 of each one's best |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for r in runs:
        ms = r["masks_stage"]
        shapes = [c["f1"] for c in r["cluster_rows"] if c.get("f1") is not None]
        body.append(f"| {r['run']} | {ms.get('seconds', 0):.1f} | {ms.get('from_alpha')} / {ms.get('computed')} | "
                    f"{r['mask_iou_median']:.3f} ({r['mask_iou_p10']:.3f}) | {r['clusters']} | {r['mean_purity']} | "
                    f"{len(shapes)} | {np.mean(shapes) if shapes else float('nan'):.3f} | "
                    f"{r['instances_with_shape']} | {r['mean_f1']} |")  # fmt: skip
    keys = sorted({k for r in runs for k in r["f1_by_instance"]}, key=int)
    body += ["", "F1 per instance (its best cluster; - where no cluster it is the majority of gave a mesh):", "",
             "| run | " + " | ".join(f"#{k}" for k in keys) + " |", "| --- |" + " --- |" * len(keys)]  # fmt: skip
    for r in runs:
        body.append(f"| {r['run']} | " + " | ".join(str(r["f1_by_instance"].get(k, "-")) for k in keys) + " |")
    write_profile("cutout-masks", res, f"Cut-outs as their own masks (world {SEED} at {SIZE} px)",
                  "method in its docstring", body)


def rewrite() -> None:
    """The tables again from the committed ``.json`` (``--summary-only``)."""
    write(json.loads(Path("benchmarks/profiles/cutout-masks.json").read_text()))


if __name__ == "__main__":
    rewrite() if "--summary-only" in sys.argv else main()
