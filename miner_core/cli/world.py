"""Commands on the synthetic world and its evaluation: ``version``, ``synth``, ``evaluate``, ``oracle``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from miner_core import __version__
from miner_core.cli.app import app, console, progress


@app.command()
def version() -> None:
    """Print the Shape Miner version."""
    console.print(__version__)


@app.command()
def synth(
    out: Annotated[Path, typer.Option("--out", help="Output folder of the world.")],
    shapes: Annotated[int, typer.Option(min=1, max=1000, help="Number of object instances N.")] = 6,
    views: Annotated[int, typer.Option(min=1, max=1000, help="Images per instance K.")] = 5,
    size: Annotated[int, typer.Option(min=16, max=4096, help="Square image side in pixels.")] = 128,
    seed: Annotated[int, typer.Option(help="Seed; the same seed gives identical bytes.")] = 0,
    families: Annotated[str, typer.Option(help="Comma-separated family names (default: all).")] = "",
    texture_mode: Annotated[str, typer.Option(help="per-image | per-instance | mixed.")] = "per-image",
    junk: Annotated[float, typer.Option(min=0.0, max=10.0, help="Junk images as a fraction of N x K.")] = 0.0,
    occluders: Annotated[float, typer.Option(min=0.0, max=1.0, help="Probability of an occluder.")] = 0.0,
    watermarks: Annotated[float, typer.Option(min=0.0, max=1.0, help="Probability of a watermark.")] = 0.0,
    check: Annotated[bool, typer.Option(help="Verify cameras re-project meshes onto masks (ray casting).")] = False,
) -> None:
    """Write a synthetic image collection with full ground truth (images, masks, parts, meshes, truth.json)."""
    from miner_core.synthetic.world import SynthConfig, generate_world

    cfg = SynthConfig(
        shapes=shapes,
        views=views,
        size=size,
        seed=seed,
        families=[f.strip() for f in families.split(",") if f.strip()],
        texture_mode=texture_mode,
        junk=junk,
        occluders=occluders,
        watermarks=watermarks,
    )
    with progress() as update:
        summary = generate_world(cfg, out, progress=lambda d, t: update("synth", d, t))
    console.print(
        f"wrote {summary.n_images} images ({summary.n_object_images} of {len(summary.instances)} "
        f"instances, {summary.n_junk} junk) to {out}"
    )
    if check:
        from miner_core.synthetic.checks import reprojection_check
        from miner_core.synthetic.scene import load_scene

        rc = reprojection_check(load_scene(out))
        console.print(
            f"reprojection IoU over {len(rc.ious)} unoccluded images: median {rc.median:.4f}, min {rc.minimum:.4f}"
        )


@app.command()
def evaluate(
    pred: Annotated[Path, typer.Option("--pred", help="Predicted mesh (PLY, OBJ, GLB, ...).")],
    gt: Annotated[Path, typer.Option("--gt", help="Ground-truth mesh.")],
    no_align: Annotated[bool, typer.Option("--no-align", help="Skip the CPD similarity alignment.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    points: Annotated[int, typer.Option(min=100, max=1_000_000, help="Points sampled per surface.")] = 10_000,
    seed: Annotated[int, typer.Option(help="Sampling seed.")] = 0,
) -> None:
    """Chamfer distance and F-score of a mesh against the truth (GT-normalised, CPD-aligned)."""
    from miner_core.io.meshes import load_mesh
    from miner_core.metrics.shape import evaluate_shape

    m = evaluate_shape(load_mesh(pred), load_mesh(gt), align=not no_align, n_points=points, seed=seed)
    if as_json:
        print(json.dumps(m.to_json(), indent=1))
        return
    t = Table("metric", "value")
    t.add_row("CD (mean of directed means)", f"{m.cd:.5f}")
    t.add_row("CD (Pix3D sum)", f"{m.cd_sum:.5f}")
    for tau, f in m.f1_at.items():
        t.add_row(f"F1@{tau:g}", f"{f:.4f}")
    t.add_row("aligned", str(m.aligned))
    console.print(t)


@app.command()
def oracle(
    scene: Annotated[Path, typer.Option("--scene", help="A world folder written by `shapeminer synth`.")],
    resolution: Annotated[int, typer.Option(min=16, max=512, help="Voxels per side.")] = 96,
    out: Annotated[Path | None, typer.Option(help="Folder to write the hull meshes to.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Visual hull of each instance from the true cameras and masks, scored against its mesh (the ceiling)."""
    from miner_core.evaluation.oracle import oracle_scene
    from miner_core.io.meshes import save_mesh
    from miner_core.synthetic.scene import load_scene

    sc = load_scene(scene)
    with progress() as update:
        results = oracle_scene(sc, resolution=resolution, progress=lambda d, t: update("visual hull", d, t))
    rows = []
    for r in results:
        row = {"instance": r.instance, "family": r.family, "views": r.n_views, **r.metrics.to_json()}
        row.pop("transform")
        if out is not None:
            row["mesh"] = str(save_mesh(r.mesh, out / f"hull_{r.instance:02d}.ply"))
        rows.append(row)
    if as_json:
        print(json.dumps({"instances": rows}, indent=1))
        return
    t = Table("instance", "family", "views", "CD", "F1@0.02", "F1@0.05", "F1@0.1", title="visual hull oracle")
    for row in rows:
        f = row["f1_at"]
        t.add_row(
            str(row["instance"]),
            row["family"],
            str(row["views"]),
            f"{row['cd']:.4f}",
            f"{f['0.02']:.3f}",
            f"{f['0.05']:.3f}",
            f"{f['0.1']:.3f}",
        )
    console.print(t)
