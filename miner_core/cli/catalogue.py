"""Commands on what is stored: ``db``, ``store``, ``shapes``, ``runs``, ``export``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer
from rich.table import Table

from miner_core.cli.app import app, catalogue, console, load_settings
from miner_core.errors import ShapeMinerError

db_app = typer.Typer(help="The catalogue database.", no_args_is_help=True)
store_app = typer.Typer(help="The object store.", no_args_is_help=True)
app.add_typer(db_app, name="db")
app.add_typer(store_app, name="store")


@db_app.command("upgrade")
def db_upgrade(
    url: Annotated[str | None, typer.Option(help="Database URL (default: SHAPEMINER_DATABASE_URL).")] = None,
) -> None:
    """Apply the catalogue migrations up to the newest (the same tables on SQLite and PostgreSQL)."""
    from miner_core.catalogue.db import check_reachable, current_revision, head_revision, make_engine, table_names
    from miner_core.catalogue.db import upgrade as run_upgrade
    from miner_core.settings import mask_url_credentials

    target = url or load_settings().database_url
    engine = make_engine(target)
    check_reachable(engine)
    before = current_revision(engine)
    run_upgrade(engine)
    console.print(
        f"{mask_url_credentials(target)}: revision {before or 'none'} -> {head_revision()}; "
        f"tables: {', '.join(table_names(engine))}"
    )


@store_app.command("gc")
def store_gc(
    apply: Annotated[
        bool, typer.Option("--apply", help="Delete the unreferenced objects (default: list them).")
    ] = False,
) -> None:
    """List the objects no catalogue row references (left by interrupted writes); delete them with --apply."""
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.filing import unreferenced_objects
    from miner_core.store.schemes import open_store

    st = load_settings()
    store = open_store(st.store_url)
    orphans = unreferenced_objects(open_catalogue(st.database_url), store)
    for key in orphans:
        console.print(key, highlight=False)
        if apply:
            store.delete(key)
    console.print(f"{len(orphans)} unreferenced objects" + (" deleted" if apply else " (use --apply to delete)"))


shapes_app = typer.Typer(help="Query the shape catalogue.", no_args_is_help=True)
runs_app = typer.Typer(help="Mining runs in the catalogue.", no_args_is_help=True)
app.add_typer(shapes_app, name="shapes")
app.add_typer(runs_app, name="runs")


@shapes_app.command("list")
def shapes_list(
    prompt: Annotated[str | None, typer.Option(help="Runs whose prompt contains this text.")] = None,
    run_name: Annotated[str | None, typer.Option("--run", help="Only this run.")] = None,
    accepted: Annotated[bool, typer.Option("--accepted", help="Only accepted shapes.")] = False,
    max_error: Annotated[float | None, typer.Option(help="Largest converged reprojection loss.")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False,
) -> None:
    """Shapes, best reprojection error first."""
    from miner_core.catalogue.queries import list_shapes

    rows = list_shapes(catalogue(), prompt, run_name, accepted, max_error)
    if as_json:
        console.print_json(json.dumps([r.to_json() for r in rows]))
        return
    t = Table("id", "run", "prompt", "cluster", "images", "loss", "1 - IoU", "accepted", "backend", "formats")
    for r in rows:
        cells = [str(r.id), r.run, r.prompt or "", str(r.cluster), str(r.images), f"{r.reprojection_loss:.4f}"]
        cells += [f"{r.one_minus_iou:.3f}", "yes" if r.accepted else "no", r.field_backend, ",".join(r.formats)]
        t.add_row(*cells)
    console.print(t)


@shapes_app.command("show")
def shapes_show(shape_id: Annotated[int, typer.Argument(help="Shape id.")]) -> None:
    """One shape as JSON: scores, object keys, cluster and every pose."""
    from miner_core.catalogue.queries import shape_detail

    console.print_json(json.dumps(shape_detail(catalogue(), shape_id)))


@shapes_app.command("export")
def shapes_export(
    shape_id: Annotated[int, typer.Argument(help="Shape id.")],
    out: Annotated[Path, typer.Option("--out", help="Output file.")],
    fmt: Annotated[str, typer.Option("--format", help="glb | ply | obj.")] = "glb",
) -> None:
    """Write a shape's mesh; a format that was not stored is converted from one that was."""
    from miner_core.catalogue.queries import shape_detail
    from miner_core.io.meshes import EXPORT_FORMATS, decode_mesh, encode_mesh
    from miner_core.store.schemes import open_store

    if fmt not in EXPORT_FORMATS:
        raise typer.BadParameter(f"must be one of {', '.join(EXPORT_FORMATS)}", param_hint="--format")
    detail = shape_detail(catalogue(), shape_id)
    keys: dict[str, str] = detail["mesh_keys"]
    if not keys:
        raise ShapeMinerError(f"shape {shape_id}: no mesh stored")
    store = open_store(load_settings().store_url)
    if fmt in keys:
        data = store.get(keys[fmt])
    else:
        src = sorted(keys)[0]
        data = encode_mesh(decode_mesh(store.get(keys[src]), src, keys[src]), fmt)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(out)
    console.print(f"shape {shape_id} -> {out} ({fmt}, {len(data)} bytes)")


@runs_app.command("list")
def runs_list(as_json: Annotated[bool, typer.Option("--json", help="Print a JSON list.")] = False) -> None:
    """Runs, newest first, with their stage, duration and counts.

    Runs whose heartbeat stopped are marked crashed first, as the service does."""
    from miner_core.catalogue.lifecycle import sweep_crashed
    from miner_core.catalogue.queries import list_runs

    factory = catalogue()
    sweep_crashed(factory, load_settings().heartbeat_timeout_s)
    rows = list_runs(factory)
    if as_json:
        console.print_json(json.dumps(rows))
        return
    t = Table("name", "source", "prompt", "status", "stage", "started", "duration", "images", "clusters", "shapes")
    for r in rows:
        dur = f"{r['duration_s']:.0f} s" if r["duration_s"] is not None else ""
        started = (r["started_at"] or "")[:19]
        t.add_row(r["name"], r["source_kind"], r["prompt"] or "", r["status"], r["stage"] or "", started, dur,
                  str(r["images"]), str(r["clusters"]), str(r["shapes"]))  # fmt: skip
    console.print(t)


@app.command()
def export(
    run_name: Annotated[str, typer.Option("--run", help="Run name.")],
    out: Annotated[Path, typer.Option("--out", help="Manifest JSON (meshes beside it).")],
) -> None:
    """The run as a JSON manifest: images with cluster, pose and error; clusters with their shape."""
    from miner_core.pipeline.mining import export_manifest

    st = load_settings()
    m = export_manifest(st.database_url, st.store_url, run_name, out)
    console.print(f"{len(m['images'])} images, {len(m['clusters'])} clusters -> {out}")
