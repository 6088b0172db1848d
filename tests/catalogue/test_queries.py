"""Query commands over a filed catalogue, on SQLite and PostgreSQL: shapes list/show/export, runs list."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from sqlalchemy import select

from miner_core.catalogue.db import make_engine, open_catalogue, upgrade
from miner_core.catalogue.filing import (
    ClusterRecord,
    ImageRecord,
    PoseRecord,
    ShapeRecord,
    ensure_run,
    file_cluster,
    file_images,
)
from miner_core.catalogue.models import Cluster, Shape
from miner_core.catalogue.queries import shape_detail
from miner_core.errors import InputError
from miner_core.io.meshes import decode_mesh, encode_mesh
from miner_core.pipeline.mining import export_manifest
from miner_core.render.figures import turntable_pngs
from miner_core.service.app import create_app
from miner_core.settings import Settings
from miner_core.store.file import FileStore
from tests.catalogue.test_catalogue import db_url  # noqa: F401  (the sqlite / postgres fixture)
from tests.cli.runner import run


def file_world(db: str, store_url: str) -> dict[str, float]:
    """Two runs: 'chairs' (prompt "office chair", two shapes, one accepted) and 'mugs' (one shape)."""
    if not db.startswith("sqlite"):
        upgrade(make_engine(db))
    factory = open_catalogue(db)
    store = FileStore(store_url)
    losses = {}
    for run_name, prompt, shapes in (
        ("chairs", "office chair", [(0.02, True), (0.30, False)]),
        ("mugs", "mug", [(0.05, True)]),
    ):
        rid = ensure_run(factory, run_name, "prompt", prompt=prompt)
        for label, (loss, ok) in enumerate(shapes):
            names = [f"{run_name}/{label}/{i}.jpg" for i in range(5)]
            ims = [ImageRecord(f"https://ex.org/{n}", hashlib.sha256(n.encode()).hexdigest()) for n in names]
            file_images(factory, rid, ims)
            K = [[60.0, 0.0, 31.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]]
            mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.3 + 0.1 * label)
            rec = ShapeRecord(
                meshes={"glb": encode_mesh(mesh, "glb"), "ply": encode_mesh(mesh, "ply")},
                reprojection_loss=loss,
                one_minus_iou=loss * 2,
                accepted=ok,
                field_backend="grid",
                thumbnails=turntable_pngs(mesh, 32, 2),
                poses=[PoseRecord(im.sha256, np.eye(3).tolist(), [0.0, 0.0, 2.5], K) for im in ims],
            )
            file_cluster(factory, store, rid, ClusterRecord(label, 0.6, [im.sha256 for im in ims], rec))
            losses[f"{run_name}/{label}"] = loss
    return losses


def test_list_show_export_and_runs(db_url: str, tmp_path: Path) -> None:  # noqa: F811
    store_url = f"file://{tmp_path}/store"
    file_world(db_url, store_url)
    env = {"SHAPEMINER_DATABASE_URL": db_url, "SHAPEMINER_STORE_URL": store_url}

    def listed(*args: str) -> list[dict]:
        r = run("shapes", "list", "--json", *args, env=env)
        assert r.returncode == 0, r.stderr
        return list(json.loads(r.stdout))

    everything = listed()
    assert [s["reprojection_loss"] for s in everything] == [0.02, 0.05, 0.30]  # best first
    assert {s["run"] for s in listed("--prompt", "CHAIR")} == {"chairs"}
    assert [s["reprojection_loss"] for s in listed("--accepted")] == [0.02, 0.05]
    assert [s["reprojection_loss"] for s in listed("--max-error", "0.04")] == [0.02]
    assert [s["run"] for s in listed("--run", "mugs")] == ["mugs"]
    piped = {**env, "COLUMNS": ""}  # as from cron: no COLUMNS (pytest-xdist's workers export COLUMNS=80)
    table = run("shapes", "list", env=piped)  # to a pipe: as wide as the rows, not rich's 80 columns
    assert table.returncode == 0 and "office chair" in table.stdout, table.stdout

    sid = everything[0]["id"]
    r = run("shapes", "show", str(sid), env=env)
    assert r.returncode == 0, r.stderr
    detail = json.loads(r.stdout)
    assert (
        len(detail["poses"]) == 5 and detail["poses"][0]["t"] == [0.0, 0.0, 2.5] and len(detail["thumbnail_keys"]) == 2
    )

    store = FileStore(store_url)
    r = run("shapes", "export", str(sid), "--format", "glb", "--out", str(tmp_path / "s.glb"), env=env)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "s.glb").read_bytes() == store.get(detail["mesh_keys"]["glb"])  # stored bytes, untouched
    r = run("shapes", "export", str(sid), "--format", "obj", "--out", str(tmp_path / "s.obj"), env=env)
    assert r.returncode == 0, r.stderr  # not stored: converted
    sphere = decode_mesh((tmp_path / "s.obj").read_bytes(), "obj")
    assert len(sphere.faces) == 320 and np.allclose(np.linalg.norm(sphere.vertices, axis=1), 0.3, atol=1e-5)

    r = run("runs", "list", "--json", env=env)
    assert r.returncode == 0, r.stderr
    runs = {x["name"]: x for x in json.loads(r.stdout)}
    assert runs["chairs"]["shapes"] == 2 and runs["chairs"]["images"] == 10 and runs["mugs"]["clusters"] == 1
    table = run("runs", "list", env=piped)
    rows = {ln.split("│")[1].strip(): ln for ln in table.stdout.splitlines() if ln.count("│") > 5}
    assert table.returncode == 0 and {"chairs", "mugs"} <= set(rows), table.stdout  # whole names, not "cha…"
    assert "…" not in table.stdout, table.stdout


def test_missing_shape_and_bad_format(tmp_path: Path) -> None:
    env = {"SHAPEMINER_DATABASE_URL": f"sqlite:///{tmp_path}/c.db", "SHAPEMINER_STORE_URL": f"file://{tmp_path}/s"}
    r = run("shapes", "show", "42", env=env)
    assert r.returncode == 1 and "shape 42: no such shape" in r.stderr
    r = run("shapes", "export", "1", "--format", "fbx", "--out", str(tmp_path / "x"), env=env)
    assert r.returncode == 2 and "--format" in r.stderr


def test_turntable_thumbnails_differ_by_azimuth() -> None:
    # an L of two boxes: no rotational symmetry about the vertical axis, so every frame differs
    a = trimesh.creation.box(extents=(1.0, 0.2, 0.3))
    b = trimesh.creation.box(extents=(0.2, 0.6, 0.3))
    b.apply_translation((0.4, 0.4, 0.0))
    frames = turntable_pngs(trimesh.util.concatenate([a, b]), 48, 4)
    assert len(frames) == 4 and all(f.startswith(b"\x89PNG") for f in frames)
    assert len(set(frames)) == 4


def test_left_out_images_are_shown_with_why(db_url: str, tmp_path: Path) -> None:  # noqa: F811
    """The images of a cluster its reconstruction left out are filed with their reasons and come back in the
    shape's detail, its API answer and its page, beside the posed ones; a reason for an image the run never
    filed is refused, and nothing of that cluster is filed."""
    if not db_url.startswith("sqlite"):
        upgrade(make_engine(db_url))
    factory, store_url = open_catalogue(db_url), f"file://{tmp_path}/store"
    rid = ensure_run(factory, "photos", "folder")
    ims = [ImageRecord(f"/photos/dino{i:04d}.png", hashlib.sha256(str(i).encode()).hexdigest()) for i in range(4)]
    file_images(factory, rid, ims)
    mesh = trimesh.creation.icosphere(subdivisions=1, radius=0.3)
    K = [[60.0, 0.0, 31.5], [0.0, 60.0, 31.5], [0.0, 0.0, 1.0]]
    why = "sees 3 reconstructed point tracks (need 16)"
    rec = ShapeRecord(meshes={"ply": encode_mesh(mesh, "ply")}, reprojection_loss=0.02, one_minus_iou=0.04,
                      accepted=True, field_backend="grid",
                      poses=[PoseRecord(im.sha256, np.eye(3).tolist(), [0.0, 0.0, 2.5], K) for im in ims[:3]],
                      left_out={ims[3].sha256: why})  # fmt: skip
    store = FileStore(store_url)
    cid = file_cluster(factory, store, rid, ClusterRecord(0, 0.6, [im.sha256 for im in ims], rec))
    bad = ShapeRecord(meshes={}, reprojection_loss=0.1, one_minus_iou=0.2, accepted=False, field_backend="grid",
                      left_out={"f" * 64: why})  # fmt: skip
    with pytest.raises(InputError, match="left-out image that is not filed"):
        file_cluster(factory, store, rid, ClusterRecord(1, 0.6, [ims[0].sha256], bad))

    with factory() as s:
        sid = s.scalar(select(Shape.id).where(Shape.cluster_id == cid))
        assert s.scalar(select(Cluster.id).where(Cluster.run_id == rid, Cluster.label == 1)) is None
    d = shape_detail(factory, sid)
    assert [p["image"] for p in d["poses"]] == [im.source for im in ims[:3]]
    assert d["left_out"] == [{"image": ims[3].source, "image_id": d["left_out"][0]["image_id"], "image_key": None,
                              "sha256": ims[3].sha256, "reason": why}]  # fmt: skip
    with TestClient(create_app(Settings(database_url=db_url, store_url=store_url, data_dir=tmp_path / "d"))) as c:
        body = c.get(f"/api/shapes/{sid}").json()
        assert body["left_out"] == [{"image_id": d["left_out"][0]["image_id"], "file": "dino0003.png",
                                     "reason": why, "image_url": None}]  # fmt: skip
        page = c.get(f"/shapes/{sid}").text
        assert "Left out of the reconstruction" in page and why in page and "dino0003.png" in page
    rows = export_manifest(db_url, store_url, "photos", tmp_path / "manifest.json")["images"]
    assert [(r["file"], r["pose"] is None, r["left_out"]) for r in rows] == [
        ("dino0000.png", False, None), ("dino0001.png", False, None), ("dino0002.png", False, None),
        ("dino0003.png", True, why)]  # fmt: skip
