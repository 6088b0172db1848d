"""Doctor checks against real components: SQLite, the local PostgreSQL, folders, a closed S3 port."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from miner_core.cli.doctor import (
    FAIL,
    OK,
    WARN,
    check_database,
    check_launcher,
    check_masks,
    check_store,
    check_weights,
    relative_paths,
    run_checks,
    settings_source,
)
from miner_core.settings import Settings

PG_URL = os.environ.get("SHAPEMINER_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def test_settings_source_names_the_data_dir(monkeypatch: pytest.MonkeyPatch) -> None:
    """The catalogue and the store that follow ``SHAPEMINER_DATA_DIR`` say so; a value of their own is env."""
    for k in list(os.environ):
        if k.startswith("SHAPEMINER_"):
            monkeypatch.delenv(k)
    assert settings_source("database_url") == "default" and settings_source("weights_dir") == "default"
    monkeypatch.setenv("SHAPEMINER_DATA_DIR", "/srv/shapeminer")
    assert settings_source("database_url") == "data_dir" and settings_source("store_url") == "data_dir"
    assert settings_source("weights_dir") == "default" and settings_source("data_dir") == "env"
    monkeypatch.setenv("shapeminer_store_url", "s3://b/p")
    assert settings_source("store_url") == "env"


def test_sqlite_default_is_reachable(tmp_path: Path) -> None:
    c = check_database(f"sqlite:///{tmp_path}/sub/catalogue.db")
    assert c.status == OK, c.detail


def test_postgres_reachable() -> None:
    c = check_database(PG_URL)
    assert c.status in (OK, WARN) and "reachable" in c.detail, c.detail


@pytest.mark.postgres
def test_postgres_revision(postgres_url: str) -> None:
    from miner_core.catalogue.db import make_engine, upgrade
    from miner_core.catalogue.models import Base

    engine = make_engine(postgres_url)
    Base.metadata.drop_all(engine)
    with engine.begin() as conn:
        conn.exec_driver_sql("DROP TABLE IF EXISTS alembic_version")
    behind = check_database(postgres_url)
    assert behind.status == WARN and "revision none" in behind.detail and "shapeminer db upgrade" in behind.detail
    upgrade(engine)
    assert check_database(postgres_url).status == OK


def test_postgres_wrong_port_fails_with_masked_password() -> None:
    c = check_database("postgresql+psycopg://postgres:hunter2@127.0.0.1:1/test")
    assert c.status == FAIL and "cannot connect" in c.detail
    assert "hunter2" not in c.detail and "***" in c.detail


def test_bad_url() -> None:
    c = check_database("not a url")
    assert c.status == FAIL and "not a database URL" in c.detail


def test_store_writable_and_not(tmp_path: Path) -> None:
    ok = check_store(Settings(store_url=f"file://{tmp_path}/store"))
    assert ok.status == OK and not any((tmp_path / "store").iterdir())  # probe removed
    blocker = tmp_path / "file"
    blocker.write_text("x")
    bad = check_store(Settings(store_url=f"file://{blocker}/store"))
    assert bad.status == FAIL and "not writable" in bad.detail


def test_s3_endpoint_down() -> None:
    s = Settings(
        store_url="s3://bucket/p",
        s3_endpoint_url="http://127.0.0.1:1",
        s3_access_key_id="k",
        s3_secret_access_key="s",
        s3_region="us-east-1",
    )
    c = check_store(s)
    assert c.status == FAIL and "127.0.0.1:1" in c.detail


def test_weights(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    missing = check_weights(Settings(weights_dir=tmp_path))  # the default: installed by `models fetch`
    assert missing.status == WARN
    assert "shapeminer models fetch dinov2_vits14_focus" in missing.detail and str(tmp_path) in missing.detail
    (tmp_path / "dinov2_vits14_focus.pth").write_bytes(b"x")
    assert check_weights(Settings(weights_dir=tmp_path)).status == OK
    official = check_weights(Settings(weights_dir=tmp_path, backbone="dino_vits8"))
    assert official.status == WARN and "dino_deitsmall8_pretrain.pth" in official.detail
    (tmp_path / "dino_deitsmall8_pretrain.pth").write_bytes(b"x")
    assert check_weights(Settings(weights_dir=tmp_path, backbone="dino_vits8")).status == OK
    hub = tmp_path / "torch" / "hub" / "checkpoints"
    hub.mkdir(parents=True)
    (hub / "dinov2_vits14_pretrain.pth").write_bytes(b"x")
    assert check_weights(Settings(weights_dir=tmp_path / "none", backbone="dinov2_vits14")).status == OK
    unknown = check_weights(Settings(backbone="resnet"))
    assert unknown.status == FAIL and "valid names" in unknown.detail and "silhouette" in unknown.detail
    assert check_weights(Settings(backbone="silhouette")).status == OK
    strict = check_weights(Settings(weights_dir=tmp_path / "none", backbone="dino_vitb16", strict=True))
    assert strict.status == WARN and "fail" in strict.detail


def test_masks(tmp_path: Path) -> None:
    missing = check_masks(Settings(mask_method="isnet", isnet_model=tmp_path / "isnet.onnx"))
    assert missing.status == WARN and "isnet.onnx" in missing.detail and "grabcut" in missing.detail
    (tmp_path / "isnet.onnx").write_bytes(b"x")
    assert check_masks(Settings(mask_method="isnet", isnet_model=tmp_path / "isnet.onnx")).status == OK
    assert check_masks(Settings(mask_method="grabcut")).status == OK
    unknown = check_masks(Settings(mask_method="rembg"))
    assert unknown.status == FAIL and "provided" in unknown.detail and "u2net" in unknown.detail
    # the default (u2net) is a registered model: missing until `models fetch`, then named with its licence
    default = check_masks(Settings(weights_dir=tmp_path))
    assert default.status == WARN and "shapeminer models fetch u2net" in default.detail
    (tmp_path / "u2net.onnx").write_bytes(b"x")
    ok = check_masks(Settings(weights_dir=tmp_path))
    assert ok.status == OK and "Apache-2.0" in ok.detail


def test_models_listed_with_licences(tmp_path: Path) -> None:
    from miner_core.cli.doctor import check_models
    from miner_core.pretrained.catalog import MODELS

    checks = {c.name: c for c in check_models(Settings(weights_dir=tmp_path))}
    assert set(checks) == {f"model {n}" for n in MODELS.names()}
    assert checks["model u2net"].status == WARN  # a missing default
    assert checks["model isnet-medium"].status == OK and "AGPL-3.0" in checks["model isnet-medium"].detail
    assert "opt-in" in checks["model isnet-medium"].detail


def test_run_checks_order(tmp_path: Path) -> None:
    s = Settings(database_url=f"sqlite:///{tmp_path}/c.db", store_url=f"file://{tmp_path}/s", device="cpu",
                 prompt_source="captions:10,clip-retrieval:5")  # fmt: skip
    from miner_core.pretrained.catalog import MODELS

    models = [f"model {n}" for n in MODELS.names()]
    sources = ["source captions", "source clip-retrieval"]
    names = ["database", "store", "device", "backbone", "masks", "runs", *models, *sources]
    assert [c.name for c in run_checks(s, environ={})] == names


def test_runs_through_prefect_warn_of_relative_paths(tmp_path: Path) -> None:
    """A Prefect worker runs its flows in the deployment's working directory: the service's relative data
    folder, SQLite file or store folder would be other ones there."""
    api = {"PREFECT_API_URL": "http://127.0.0.1:4200/api"}
    rel = Settings(data_dir=Path("shapeminer-data"), run_launcher="prefect")
    c = check_launcher(rel, api)
    assert c.status == WARN and "http://127.0.0.1:4200/api" in c.detail
    assert "the data folder shapeminer-data" in c.detail and "sqlite:///shapeminer-data/catalogue.db" in c.detail
    assert "file://shapeminer-data/store" in c.detail
    assert relative_paths(Settings(data_dir=tmp_path)) == []  # the catalogue and the store follow it
    mixed = Settings(data_dir=Path("rel"), database_url="postgresql+psycopg://h/db", store_url="s3://b/p")
    assert relative_paths(mixed) == ["the data folder rel"]
    driver = Settings(data_dir=tmp_path, database_url="sqlite+pysqlite:///c.db")
    assert relative_paths(driver) == ["the catalogue sqlite+pysqlite:///c.db"]
    assert relative_paths(Settings(data_dir=tmp_path, database_url="sqlite://")) == []  # in memory: no file
    assert check_launcher(Settings(data_dir=tmp_path, run_launcher="prefect"), api).status == OK
    # auto: Prefect only when PREFECT_API_URL is set; a background process needs no shared paths
    assert check_launcher(rel.model_copy(update={"run_launcher": "auto"}), api).status == WARN
    local = check_launcher(rel.model_copy(update={"run_launcher": "auto"}), {})
    assert local.status == OK and local.detail.startswith("subprocess")


def test_each_configured_source_is_probed_and_says_why_not(tmp_path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    from miner_core.cli.doctor import FAIL, OK, WARN, check_sources

    rows = [{"url": "https://x.example/1.jpg", "caption": "a chair"}]
    pq.write_table(pa.Table.from_pylist(rows), tmp_path / "c.parquet")
    s = Settings(prompt_source="captions,clip-retrieval", caption_index=str(tmp_path / "c.parquet"),
                 data_dir=tmp_path / "data")  # fmt: skip
    captions, knn = check_sources(s)
    assert (captions.name, captions.status) == ("source captions", OK)
    assert "1 rows in 1 parquet file," in captions.detail
    assert knn.status == WARN and "SHAPEMINER_KNN_ENDPOINT" in knn.detail  # not configured: the dead default is gone
    (bad,) = check_sources(Settings(prompt_source="laion-public"))
    assert bad.status == FAIL and "valid names" in bad.detail
