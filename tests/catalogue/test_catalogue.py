"""The catalogue on SQLite and PostgreSQL: migrations, upserts, the write protocol, failures."""

from __future__ import annotations

import hashlib
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue.db import (
    CatalogueError,
    current_revision,
    head_revision,
    make_engine,
    open_catalogue,
    table_names,
    upgrade,
)
from miner_core.catalogue.filing import (
    ClusterRecord,
    ImageRecord,
    PoseRecord,
    ShapeRecord,
    ensure_run,
    file_cluster,
    file_images,
    unreferenced_objects,
)
from miner_core.catalogue.models import Base, Cluster, Image, Pose, Run, Shape
from miner_core.store.file import FileStore
from miner_core.store.s3 import S3Store, StoreError
from tests.cli.runner import run

TABLES = ["clusters", "images", "poses", "reviews", "runs", "shapes"]


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path}/catalogue.db"
    url: str = request.getfixturevalue("postgres_url")
    engine = make_engine(url)
    Base.metadata.drop_all(engine)  # each test starts from an empty database
    with engine.begin() as conn:
        conn.exec_driver_sql("DROP TABLE IF EXISTS alembic_version")
    engine.dispose()
    return url


def records(n: int = 4, seed: int = 0) -> tuple[list[ImageRecord], ClusterRecord]:
    rng = np.random.default_rng(seed)
    ims = [ImageRecord(source=f"https://example.org/{i}.jpg", sha256=hashlib.sha256(bytes([i, seed])).hexdigest(),
                       width=640, height=480) for i in range(n)]  # fmt: skip
    poses = [
        PoseRecord(
            im.sha256, rng.normal(size=(3, 3)).tolist(), rng.normal(size=3).tolist(), rng.normal(size=(3, 3)).tolist()
        )
        for im in ims
    ]
    shape = ShapeRecord(
        meshes={"glb": b"glb-bytes-%d" % seed, "ply": b"ply-bytes-%d" % seed},
        reprojection_loss=0.05,
        one_minus_iou=0.12,
        accepted=False,
        field_backend="grid",
        views_disagreeing=0.6,
        rejected_reason="60% of its views disagree with the hull of the others (at most 40%)",
        thumbnails=[b"png-%d" % seed],
        poses=poses,
    )
    return ims, ClusterRecord(label=0, threshold=0.6, image_sha256=[im.sha256 for im in ims], shape=shape)


def counts(factory: sessionmaker[Session]) -> dict[str, int]:
    with factory() as s:
        return {
            m.__tablename__: int(s.scalar(select(func.count()).select_from(m)) or 0)
            for m in (Run, Image, Cluster, Shape, Pose)
        }


class TestMigrations:
    def test_upgrade_builds_the_models_tables(self, db_url: str) -> None:
        from alembic.autogenerate import compare_metadata
        from alembic.runtime.migration import MigrationContext

        engine = make_engine(db_url)
        assert current_revision(engine) is None
        upgrade(engine)
        assert current_revision(engine) == head_revision() and table_names(engine) == TABLES
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
        assert diff == []  # the migration builds exactly what the models declare

    def test_new_sqlite_file_is_upgraded_on_open(self, tmp_path: Path) -> None:
        factory = open_catalogue(f"sqlite:///{tmp_path}/sub/new.db")
        assert table_names(factory.kw["bind"]) == TABLES

    @pytest.mark.postgres
    def test_postgres_behind_the_migrations_says_so(self, postgres_url: str) -> None:
        engine = make_engine(postgres_url)
        Base.metadata.drop_all(engine)
        with engine.begin() as conn:
            conn.exec_driver_sql("DROP TABLE IF EXISTS alembic_version")
        with pytest.raises(CatalogueError, match="shapeminer db upgrade"):
            open_catalogue(postgres_url)

    def test_unreachable_database_names_the_url_masked(self) -> None:
        with pytest.raises(
            CatalogueError, match=r"postgresql\+psycopg://u:\*\*\*@127\.0\.0\.1:1/x: database unreachable"
        ):
            open_catalogue("postgresql+psycopg://u:secret@127.0.0.1:1/x")

    def test_cli_upgrade_on_both(self, db_url: str) -> None:
        r = run("db", "upgrade", "--url", db_url)
        assert r.returncode == 0, r.stderr
        # rich wraps long lines (a longer temporary path moves the break): compare with whitespace collapsed
        assert "tables: clusters, images, poses, reviews, runs, shapes" in " ".join(r.stdout.split())


class TestFiling:
    def test_file_then_refile_adds_nothing_and_arrays_are_exact(self, db_url: str, tmp_path: Path) -> None:
        factory = open_catalogue(db_url, auto_upgrade_sqlite=True) if db_url.startswith("sqlite") else None
        if factory is None:
            upgrade(make_engine(db_url))
            factory = open_catalogue(db_url)
        store = FileStore(f"file://{tmp_path}/store")
        ims, cl = records()
        for _ in range(2):
            run_id = ensure_run(factory, "chairs-2026-12-14", "prompt", prompt="chair")
            file_images(factory, run_id, ims)
            file_cluster(factory, store, run_id, cl)
        assert counts(factory) == {"runs": 1, "images": 4, "clusters": 1, "shapes": 1, "poses": 4}
        assert len(list(store.keys())) == 3  # two meshes and a thumbnail, each once
        assert unreferenced_objects(factory, store) == []
        with factory() as s:
            pose = s.scalars(select(Pose).join(Image).where(Image.sha256 == ims[2].sha256)).one()
            assert pose.R == cl.shape.poses[2].R and pose.K == cl.shape.poses[2].K  # float64 bit-exact
            assert np.array_equal(np.array(pose.t), np.array(cl.shape.poses[2].t))
            shape = s.scalars(select(Shape)).one()
            assert store.get(shape.mesh_keys["glb"]) == b"glb-bytes-0"
            assert (shape.accepted, shape.views_disagreeing) == (False, 0.6)
            assert shape.rejected_reason == cl.shape.rejected_reason

    def test_cluster_of_unfiled_images_is_refused_before_any_row(self, tmp_path: Path) -> None:
        factory = open_catalogue(f"sqlite:///{tmp_path}/c.db")
        run_id = ensure_run(factory, "r", "folder", source="/data")
        _, cl = records()
        with pytest.raises(Exception, match="not filed"):
            file_cluster(factory, FileStore(f"file://{tmp_path}/s"), run_id, cl)
        assert counts(factory)["clusters"] == 0 and counts(factory)["shapes"] == 0

    @pytest.mark.s3
    def test_store_down_mid_write_leaves_no_row_and_the_retry_completes(self, tmp_path: Path) -> None:
        """A real endpoint stops after the cluster's first object: a clear error and no row; once it is back
        on the same port, filing again completes and nothing is left unreferenced."""
        from moto.server import ThreadedMotoServer

        server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
        server.start()
        host, port = server.get_host_and_port()
        endpoint = f"http://{host}:{port}"
        store = S3Store("s3://flaky", endpoint, "us-east-1", "test", "test", max_attempts=2, connect_timeout=0.5)
        store.client.create_bucket(Bucket="flaky")
        factory = open_catalogue(f"sqlite:///{tmp_path}/c.db")
        ims, cl = records(seed=1)
        run_id = ensure_run(factory, "r", "urls", source="list.txt")
        file_images(factory, run_id, ims)
        real_put = store.put

        def put_then_stop(data: bytes, kind: str, suffix: str = "") -> str:
            key = real_put(data, kind, suffix)
            server.stop()  # the endpoint goes away in the middle of the cluster's writes
            return key

        store.put = put_then_stop  # type: ignore[method-assign]
        try:
            with pytest.raises(StoreError, match=f"endpoint {endpoint}"):
                file_cluster(factory, store, run_id, cl)
            assert counts(factory)["clusters"] == 0 and counts(factory)["shapes"] == 0  # no row: no dangling key
            server = ThreadedMotoServer(ip_address="127.0.0.1", port=port, verbose=False)  # back, same state
            server.start()
            store.put = real_put  # type: ignore[method-assign]
            file_cluster(factory, store, run_id, cl)
            assert counts(factory)["shapes"] == 1 and unreferenced_objects(factory, store) == []
        finally:
            server.stop()


@pytest.mark.postgres
def test_two_processes_file_the_same_run_at_once(postgres_url: str, tmp_path: Path) -> None:
    upgrade(make_engine(postgres_url))
    factory = open_catalogue(postgres_url)
    with factory() as s, s.begin():
        s.query(Pose).delete()
        s.query(Shape).delete()
        s.query(Image).delete()
        s.query(Cluster).delete()
        s.query(Run).delete()
    code = f"""
import sys
from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.filing import ensure_run, file_images, file_cluster
from miner_core.store.file import FileStore
from tests.catalogue.test_catalogue import records
f = open_catalogue({postgres_url!r})
st = FileStore("file://{tmp_path}/store")
ims, cl = records()
for _ in range(5):
    rid = ensure_run(f, "race", "prompt", prompt="chair")
    file_images(f, rid, ims)
    file_cluster(f, st, rid, cl)
print("ok")
"""
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              cwd=Path(__file__).parents[2]) for _ in range(2)]  # fmt: skip
    outs = [p.communicate(timeout=120) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-2000:] for o in outs]
    assert counts(factory) == {"runs": 1, "images": 4, "clusters": 1, "shapes": 1, "poses": 4}


def test_store_gc_lists_then_deletes_orphans(tmp_path: Path) -> None:
    db, store_url = f"sqlite:///{tmp_path}/c.db", f"file://{tmp_path}/store"
    factory = open_catalogue(db)
    store = FileStore(store_url)
    ims, cl = records()
    rid = ensure_run(factory, "r", "folder", source="/x")
    file_images(factory, rid, ims)
    file_cluster(factory, store, rid, cl)
    orphan = store.put(b"left by an interrupted write", "meshes", ".glb")
    env = {"SHAPEMINER_DATABASE_URL": db, "SHAPEMINER_STORE_URL": store_url}
    r = run("store", "gc", env=env)
    assert r.returncode == 0, r.stderr
    assert orphan in r.stdout and "1 unreferenced objects (use --apply" in r.stdout and store.exists(orphan)
    r = run("store", "gc", "--apply", env=env)
    assert r.returncode == 0 and not store.exists(orphan)
    assert len(list(store.keys())) == 3  # the referenced objects stay


def _open_and_count(url: str) -> int:
    from sqlalchemy import func, select

    from miner_core.catalogue.models import Run

    with open_catalogue(url)() as s:
        return int(s.scalar(select(func.count()).select_from(Run)) or 0)


def test_processes_opening_a_new_sqlite_catalogue_at_once_upgrade_it_once(tmp_path: Path) -> None:
    """A run's command and the service watching it open a new SQLite file together: every process gets the
    catalogue (before the migration lock, the losers failed with 'table runs already exists')."""
    import multiprocessing

    url = f"sqlite:///{tmp_path}/fresh.db"
    with multiprocessing.get_context("spawn").Pool(4) as pool:
        assert pool.map(_open_and_count, [url] * 8) == [0] * 8
    assert current_revision(make_engine(url)) == head_revision()
