"""The ``shapeminer`` console script: the library's commands plus the ones that run Prefect flows.

:mod:`miner_core.cli` never imports Prefect; this module adds ``mine`` (the mining flows) and ``demo``
(a synthetic world mined through the flow) to its app.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.table import Table

from miner_core.cli import app, console, err_console, load_settings, main, progress
from miner_core.errors import ShapeMinerError

__all__ = ["app", "main"]


@contextlib.contextmanager
def queued(name: str, kind: str, prompt: str | None, source: str | None) -> Iterator[None]:
    """The run ``queued`` in the catalogue from the command's start (the ephemeral Prefect API takes seconds to
    come up before the flow starts), so that its duration is the command's wall time; when the command fails
    before the flow started, the run is recorded failed with why instead of staying queued."""
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.lifecycle import fail_unfinished, queue_run
    from miner_core.pipeline.run_names import check_run_name
    from miner_core.settings import get_settings

    check_run_name(name)
    factory = open_catalogue(get_settings().database_url)
    queue_run(factory, name, kind, prompt=prompt, source=source)
    try:
        yield
    except BaseException as e:
        fail_unfinished(factory, name, f"{type(e).__name__}: {e}"[:2000])
        raise


@app.command()
def mine(
    folder: Annotated[Path | None, typer.Option(help="Folder of images to mine.")] = None,
    masks: Annotated[Path | None, typer.Option(help="Folder of masks matched by file stem.")] = None,
    prompt: Annotated[str | None, typer.Option(help="Text prompt: acquire images first.")] = None,
    source: Annotated[
        str | None,
        typer.Option(help="Source(s) for --prompt: wikimedia | openverse | captions | clip-retrieval, or a mix with "
                     "quotas, wikimedia:200,openverse:100 (default: SHAPEMINER_PROMPT_SOURCE)."),
    ] = None,
    num_images: Annotated[int, typer.Option(min=1, max=100_000, help="Images to acquire for --prompt.")] = 200,
    name: Annotated[str | None, typer.Option(help="Run name (a rerun with the same name resumes).")] = None,
    min_size: Annotated[int, typer.Option(min=2, help="Smallest cluster reconstructed.")] = 5,
    iters: Annotated[int, typer.Option(min=1, max=100_000, help="Bundle-adjustment steps per cluster.")] = 800,
    dask: Annotated[
        str | None, typer.Option(help="Run the tasks on the Dask cluster at this address (default: a thread pool).")
    ] = None,
) -> None:
    """Mine shapes through the Prefect flow (ephemeral Prefect API unless PREFECT_API_URL is set)."""
    if (folder is None) == (prompt is None):
        raise typer.BadParameter("give exactly one of --folder, --prompt", param_hint="--folder/--prompt")
    from miner_core.pipeline.run_names import default_folder_run_name, default_run_name
    from miner_core.settings import get_settings

    if folder is not None and not folder.is_dir():
        raise ShapeMinerError(f"{folder}: not a folder")
    if folder is not None:
        name = name or default_folder_run_name(folder)
    else:
        assert prompt is not None
        name = name or default_run_name(prompt)
    # queued before Prefect is imported and its API comes up: the run's duration is the command's wall time
    with queued(name, "folder" if folder else "prompt", prompt, str(folder.resolve()) if folder else None):
        from flows.mining import gpu_resources, mine_folder, mine_prompt, with_runner

        address = dask or get_settings().dask_address
        resources = gpu_resources(address)
        if address:
            err_console.print(f"dask {address}: reconstruction " + (f"needs {resources}" if resources else
                              "runs on any worker (no worker declares a GPU resource)"), style="dim")  # fmt: skip
        if folder is not None:
            summary = with_runner(mine_folder, address)(str(folder.resolve()), str(masks.resolve()) if masks else None,
                                  name, min_size, iters, resources)  # fmt: skip
        else:
            summary = with_runner(mine_prompt, address)(prompt, source, num_images, name, min_size, iters, resources)
    console.print_json(json.dumps(summary))


@app.command()
def demo(
    out: Annotated[Path | None, typer.Option(help="Output folder (default: <data_dir>/demo).")] = None,
    shapes: Annotated[int, typer.Option(min=1, max=50, help="Object instances in the world.")] = 8,
    views: Annotated[int, typer.Option(min=5, max=100, help="Images per instance.")] = 12,
    size: Annotated[int, typer.Option(min=48, max=512, help="Image side in pixels.")] = 96,
    junk: Annotated[float, typer.Option(min=0.0, max=1.0, help="Junk images, as a fraction of the others.")] = 0.05,
    seed: Annotated[int, typer.Option(help="Seed of the world (1: a typical one, see the README).")] = 1,
    iters: Annotated[int, typer.Option(min=1, max=100_000, help="Bundle-adjustment steps per cluster.")] = 800,
) -> None:
    """Generate a synthetic world, mine it through the flow on the embedded defaults, score it against the truth.

    The scores are the clustering's NMI and each shape's F1; the pictures are the clusters, the error-vs-F1
    filter and the mesh turntables."""
    from flows.mining import mine_folder
    from miner_core.pipeline.demo import demo_report, demo_world
    from miner_core.pipeline.mining import export_manifest

    st = load_settings()
    target = (out or st.data_dir / "demo").resolve()
    if target.exists() and any(target.iterdir()) and not (target / "summary.json").exists():
        raise ShapeMinerError(f"{target}: exists and is not a demo folder; give --out")
    name = f"demo-{target.name}-s{seed}-{shapes}x{views}"
    with progress() as update:
        scene = demo_world(target / "world", shapes, views, size, seed, junk, progress=update)
    err_console.print(f"mining {len(scene.truth.images)} images through the flow (run {name}) ...")
    with queued(name, "folder", None, str(scene.root / "images")):
        summary = mine_folder(str(scene.root / "images"), str(scene.root / "masks"), name, min(5, views), iters)
    manifest = export_manifest(st.database_url, st.store_url, name, target / "manifest.json")
    with progress() as update:
        rep = demo_report(manifest, scene, target, st.accept_max_loss, progress=update,
                          accept_max_asymmetry=st.accept_max_asymmetry)  # fmt: skip
    sc = rep.score
    t = Table("cluster", "images", "truth", "purity", "shape", "reproj. loss", "asymmetry", "accepted", "F1@0.05",
              title=f"run {name}: {summary['clusters']} clusters, {summary['shapes']} shapes, "
              f"{summary['accepted']} accepted (loss <= {st.accept_max_loss:g}, "
              f"mirror asymmetry <= {st.accept_max_asymmetry:g})")  # fmt: skip
    for c in sc.clusters:
        t.add_row(str(c.cluster), str(c.size), f"#{c.instance} {c.family}" if c.instance is not None else "junk",
                  f"{c.purity:.2f}", str(c.shape_id or "-"),
                  f"{c.reprojection_error:.3f}" if c.reprojection_error is not None else "-",
                  f"{c.mirror_asymmetry:.4f}" if c.mirror_asymmetry is not None else "-",
                  {True: "yes", False: "no", None: "-"}[c.accepted],
                  f"{c.f1:.3f}" if c.f1 is not None else "-")  # fmt: skip
    console.print(t)
    acc, every = sc.accepted_f1, sc.shape_f1
    accepted = f"{len(acc)}, mean F1@0.05 {np.mean(acc):.3f}" if acc else "none"
    scored = f"; all {len(every)} shapes: mean F1@0.05 {np.mean(every):.3f}" if every else ""
    console.print(
        f"clustering: NMI {sc.nmi:.3f}, ARI {sc.ari:.3f}, purity {sc.purity:.3f}; {sc.clustered} of "
        f"{sc.object_images} object images clustered, {sc.instances} true instances. Accepted shapes: "
        f"{accepted}{scored}."
    )
    backbone_fb = [f for f in manifest["run"]["fallbacks"] if f.get("component") == "backbone"]
    if backbone_fb or st.backbone == "silhouette":
        why = backbone_fb[0]["reason"] if backbone_fb else "SHAPEMINER_BACKBONE=silhouette"
        console.print(
            f"[yellow]backbone: the weights-free stand-in `silhouette` is in use[/] ({why}). For DINOv2 features "
            "run `shapeminer models fetch` (or `make install`) and keep SHAPEMINER_BACKBONE=dinov2_vits14_focus "
            "(the default); `shapeminer doctor` checks it.",
            soft_wrap=True,
        )
    else:
        from miner_core.pretrained.catalog import MODELS

        lic = f"; {MODELS.get(st.backbone).licence}" if st.backbone in MODELS else ""
        console.print(f"backbone: {st.backbone}{lic} (clusters and co-part keypoints)", soft_wrap=True)
    console.print(
        f"masks: the world's true silhouettes (provided); folders mined without masks use {st.mask_method}",
        soft_wrap=True,
    )
    console.print(
        f"world:      {scene.root}\nmanifest:   {target / 'manifest.json'}\nclusters:   {rep.clusters_picture}\n"
        f"error/F1:   {rep.error_picture}\nturntables: {rep.turntables_picture}\nsummary:    {rep.summary_json}"
    )


if __name__ == "__main__":
    main()
