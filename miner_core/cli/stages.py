"""Commands that run one stage of the method on a folder: ``reconstruct``, ``embed``, ``cluster``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from miner_core.cli.app import app, console, err_console, load_settings, progress


def _copart_backbone(backbone: str | None, weights: Path | None) -> tuple[Any, list[dict[str, Any]]]:
    """The backbone of the co-part keypoints (the setting's unless named) and its fallback record, warned."""
    from dataclasses import asdict

    from miner_core.features.backbones import resolve_backbone

    st = load_settings()
    rb = resolve_backbone(backbone or st.backbone, weights, st.weights_dir, st.resolved_device(), strict=st.strict)
    if rb.fallback is None:
        return rb.backbone, []
    err_console.print(f"warning: {rb.fallback.requested} unavailable; using {rb.fallback.used}", markup=False)
    return rb.backbone, [asdict(rb.fallback)]


MASKS_HELP = (
    "Folder of masks matched by file stem (default ../masks; where it does not exist, the images' transparency)."
)


@app.command()
def reconstruct(
    folder: Annotated[Path, typer.Option("--folder", help="Folder with the cluster's images.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder (mesh.ply, mesh.glb, cameras.json, report.json).")],
    masks: Annotated[Path | None, typer.Option(help=MASKS_HELP)] = None,
    cameras: Annotated[Path | None, typer.Option(help="Initial cameras JSON (OpenCV, world-to-camera).")] = None,
    keypoints: Annotated[Path | None, typer.Option(help="Keypoints JSON: initial cameras by factorization.")] = None,
    backbone: Annotated[
        str | None,
        typer.Option(help="Backbone of the co-part keypoints when neither file is given (default: setting)."),
    ] = None,
    weights: Annotated[Path | None, typer.Option(help="Weights file of the backbone.")] = None,
    backend: Annotated[str, typer.Option(help="Field backend: grid | mlp.")] = "grid",
    iters: Annotated[int, typer.Option(min=1, max=100_000, help="Optimisation steps.")] = 800,
    camera_prior: Annotated[
        str | None,
        typer.Option(help="Cameras from keypoints: upright (level cameras) | none (paper Eq. 4). Default: setting."),
    ] = None,
    pose_search: Annotated[
        bool | None,
        typer.Option(
            "--pose-search/--no-pose-search",
            help="Upright cameras: the silhouettes settle the depth reversal and the poses among keypoint "
            "hypotheses, alternated with bundle adjustment. Default: setting.",
        ),
    ] = None,
    tracks: Annotated[
        str | None,
        typer.Option(
            help="Without --cameras or --keypoints: auto (points when they place enough images, else copart) | "
            "copart (co-part keypoints on the backbone; clusters of different instances) | points (SIFT point "
            "tracks and incremental structure from motion; photographs of one object). Default: setting."
        ),
    ] = None,
    freeze_focal: Annotated[bool, typer.Option(help="Do not adjust focal lengths.")] = False,
    freeze_cameras: Annotated[bool, typer.Option(help="Do not adjust any camera parameter.")] = False,
    seed: Annotated[int, typer.Option(help="Seed.")] = 0,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda.")] = "auto",
) -> None:
    """Reconstruct one cluster: bundle-adjusting occupancy field from silhouettes, mesh and reprojection error.

    Initial cameras come from --cameras, from --keypoints (factorization), or else from the tracks of every
    image in the folder (--tracks: co-part keypoints, or point tracks)."""

    from miner_core.recon.cluster_reconstruction import reconstruct_cluster
    from miner_core.recon.optimize import ReconConfig

    tracks = tracks or load_settings().tracks
    needs_backbone = cameras is None and keypoints is None and tracks != "points"
    bb, fallbacks = _copart_backbone(backbone, weights) if needs_backbone else (None, [])
    cfg = ReconConfig(
        backend=backend,
        iters=iters,
        seed=seed,
        device=device,
        optimize_rotation=not freeze_cameras,
        optimize_translation=not freeze_cameras,
        optimize_focal=not (freeze_cameras or freeze_focal),
    )
    with progress() as update:
        res = reconstruct_cluster(
            folder,
            out,
            cfg,
            masks_dir=masks,
            cameras_file=cameras,
            keypoints_file=keypoints,
            progress=lambda d, t, loss: update("bundle adjustment", d, t),
            backbone=bb,
            fallbacks=fallbacks,
            camera_prior=camera_prior or load_settings().camera_prior,
            pose_search=load_settings().pose_search if pose_search is None else pose_search,
            max_side=load_settings().recon_max_side,
            keypoint_source=tracks,
        )
    c = res.report.cluster
    console.print(
        f"mesh: {res.mesh_ply} ({c.faces} faces); reprojection loss {c.reprojection_loss:.4f}, "
        f"1 - IoU {c.one_minus_iou:.4f}; report: {res.report_json}"
    )


@app.command()
def embed(
    folder: Annotated[Path, typer.Option("--folder", help="Folder of images.")],
    out: Annotated[Path, typer.Option("--out", help="Output .npz (arrays names, embeddings).")],
    backbone: Annotated[str | None, typer.Option(help="Backbone name (default: the setting).")] = None,
    weights: Annotated[Path | None, typer.Option(help="Weights file of the backbone.")] = None,
    augmentations: Annotated[int, typer.Option(min=0, max=1000, help="Augmentations pooled per image.")] = 10,
    masks: Annotated[Path | None, typer.Option(help="Folder of masks matched by file stem.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the augmentations.")] = 0,
) -> None:
    r"""Embed a folder: z = \[max, mean, min] of the CLS features of N augmentations of each image (paper Eq. 1)."""
    from miner_core.features.backbones import resolve_backbone
    from miner_core.features.embed import embed_collection
    from miner_core.features.grouping import collection_for

    st = load_settings()
    device = st.resolved_device()
    rb = resolve_backbone(backbone or st.backbone, weights, st.weights_dir, device, strict=st.strict)
    fallbacks = [rb.fallback] if rb.fallback is not None else []
    with progress() as update:
        col, mask_fallbacks = collection_for(
            folder, rb.backbone, masks, None, st.mask_options(device), st.strict, update
        )
        emb = embed_collection(col, rb.backbone, augmentations, seed, progress=lambda d, t: update("embed", d, t))
    for f in fallbacks + mask_fallbacks:
        err_console.print(f"warning: {f.component} {f.requested} unavailable; used {f.used}", markup=False)
    emb.save(out)
    for name, reason in emb.skipped:
        err_console.print(f"skipped {name}: {reason}", markup=False, highlight=False)
    console.print(f"{len(emb.names)} embeddings of dimension {emb.embeddings.shape[1]} -> {out}")


@app.command()
def cluster(
    folder: Annotated[Path, typer.Option("--folder", help="Folder of images.")],
    json_out: Annotated[Path, typer.Option("--json", help="Output JSON (images with their cluster, clusters).")],
    masks: Annotated[Path | None, typer.Option(help="Folder of masks matched by file stem.")] = None,
    embeddings: Annotated[Path | None, typer.Option(help="Precomputed embeddings .npz (skips embedding).")] = None,
    backbone: Annotated[str | None, typer.Option(help="Backbone name (default: the setting).")] = None,
    weights: Annotated[Path | None, typer.Option(help="Weights file of the backbone.")] = None,
    augmentations: Annotated[int, typer.Option(min=0, max=1000, help="Augmentations pooled per image.")] = 10,
    threshold: Annotated[
        list[float] | None, typer.Option(help="Distance threshold(s) to sweep (repeat the option).")
    ] = None,
    min_size: Annotated[int, typer.Option(min=1, help="Smallest usable cluster.")] = 5,
    linkage: Annotated[str, typer.Option(help="average | complete | single | ward.")] = "average",
    metric: Annotated[str, typer.Option(help="cosine | euclidean.")] = "cosine",
    method: Annotated[str, typer.Option(help="auto | full | knn.")] = "auto",
    seed: Annotated[int, typer.Option(help="Seed of the augmentations.")] = 0,
) -> None:
    """Group images by shape: embeddings -> agglomerative clustering with a distance-threshold sweep."""
    from miner_core.features.clusterers import DEFAULT_THRESHOLDS, ClusterConfig
    from miner_core.features.grouping import group_folder, no_cluster_reason
    from miner_core.features.rigid_groups import RigidGroupConfig

    st = load_settings()
    cfg = ClusterConfig(
        thresholds=tuple(threshold) if threshold else DEFAULT_THRESHOLDS,
        min_size=min_size,
        linkage=linkage,
        metric=metric,
        method=method,  # type: ignore[arg-type]
    )
    with progress() as update:
        g = group_folder(
            folder,
            mask_dir=masks,
            embeddings=embeddings,
            backbone=backbone or st.backbone,
            weights=weights,
            weights_dir=st.weights_dir,
            device=st.resolved_device(),
            augmentations=augmentations,
            mask_options=st.mask_options(),
            strict=st.strict,
            cluster=cfg,
            seed=seed,
            progress=update,
            register=RigidGroupConfig() if st.merge_registered else None,
        )
    data = g.to_json()
    json_out.parent.mkdir(parents=True, exist_ok=True)
    json_out.write_text(json.dumps(data, indent=1))
    for f in g.fallbacks:
        err_console.print(f"warning: {f.component} {f.requested} unavailable; used {f.used}", markup=False)
    n_in = sum(1 for im in data["images"] if im["cluster"] is not None)
    console.print(
        f"{len(data['clusters'])} clusters holding {n_in} of {len(data['images'])} images at threshold "
        f"{g.clustering.threshold:g} ({g.backbone}); {len(g.skipped)} skipped -> {json_out}"
    )
    reason = no_cluster_reason(data, min_size)
    if reason:
        err_console.print(f"warning: {reason}", markup=False)
