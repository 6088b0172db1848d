"""Settings: embedded defaults, env prefix, validation, masking."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from miner_core.errors import ConfigError
from miner_core.settings import SECRETS_KEY, Settings, mask_url_credentials, read_settings, url_has_credentials


def test_defaults_are_embedded(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(__import__("os").environ):
        if k.startswith("SHAPEMINER_"):
            monkeypatch.delenv(k)
    s = Settings()
    assert s.database_url == "sqlite:///shapeminer-data/catalogue.db"
    assert s.store_url == "file://shapeminer-data/store"
    assert s.weights_dir == Path("shapeminer-data/weights")
    assert s.device == "auto" and s.backbone == "dinov2_vits14_focus" and s.s3_endpoint_url is None
    assert s.mask_method == "u2net" and s.recon_max_side == 160 and s.model_cache is None
    assert s.merge_registered is True  # tests/conftest.py turns it off for the suite's mining runs


def test_catalogue_and_store_follow_the_data_dir(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """A data folder of its own carries the embedded catalogue and store with it (a service and a Prefect
    worker in other working directories that name one data folder file into one catalogue); a catalogue
    or store of their own still win, and the installed models stay put."""
    for k in list(__import__("os").environ):
        if k.startswith("SHAPEMINER_"):
            monkeypatch.delenv(k)
    monkeypatch.setenv("SHAPEMINER_DATA_DIR", str(tmp_path / "d"))
    s = Settings()
    assert s.database_url == f"sqlite:///{tmp_path}/d/catalogue.db"
    assert s.store_url == f"file://{tmp_path}/d/store"
    assert s.weights_dir == Path("shapeminer-data/weights")
    from miner_core.catalogue.db import make_engine

    assert make_engine(s.database_url).url.database == f"{tmp_path}/d/catalogue.db"
    monkeypatch.setenv("shapeminer_database_url", "postgresql+psycopg://u@127.0.0.1/test")
    s = Settings()
    assert s.database_url == "postgresql+psycopg://u@127.0.0.1/test" and s.store_url == f"file://{tmp_path}/d/store"
    monkeypatch.delenv("shapeminer_database_url")
    assert Settings(data_dir=Path("rel"), store_url="s3://b/p").database_url == "sqlite:///rel/catalogue.db"
    assert Settings(data_dir=Path("rel"), store_url="s3://b/p").store_url == "s3://b/p"


def test_env_prefix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHAPEMINER_DATABASE_URL", "postgresql+psycopg://u:pw@127.0.0.1/test")
    monkeypatch.setenv("SHAPEMINER_STORE_URL", "s3://bucket/prefix")
    monkeypatch.setenv("SHAPEMINER_S3_ENDPOINT_URL", "http://127.0.0.1:9000")
    monkeypatch.setenv("SHAPEMINER_S3_SECRET_ACCESS_KEY", "topsecret")
    monkeypatch.setenv("SHAPEMINER_BACKBONE", "dinov2_vits14")
    monkeypatch.setenv("SHAPEMINER_WEIGHTS_DIR", "/w")
    monkeypatch.setenv("SHAPEMINER_DEVICE", "cpu")
    s = Settings()
    assert s.store_url == "s3://bucket/prefix" and s.backbone == "dinov2_vits14" and s.device == "cpu"
    assert s.weights_dir == Path("/w") and s.s3_endpoint_url == "http://127.0.0.1:9000"
    shown = s.masked()
    assert shown["database_url"] == "postgresql+psycopg://u:***@127.0.0.1/test"
    assert shown["s3_secret_access_key"] == "********"
    assert "topsecret" not in repr(s) and "topsecret" not in str(shown)
    assert s.resolved_device() == "cpu"


def test_validation(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SHAPEMINER_DEVICE", "tpu")
    with pytest.raises(ValidationError, match="device"):
        Settings()
    monkeypatch.setenv("SHAPEMINER_DEVICE", "cuda:1")
    monkeypatch.setenv("SHAPEMINER_STORE_URL", "ftp://x")
    with pytest.raises(ValidationError, match="store URL"):
        Settings()
    monkeypatch.delenv("SHAPEMINER_STORE_URL")
    assert Settings().camera_prior == "upright"
    monkeypatch.setenv("SHAPEMINER_CAMERA_PRIOR", "none")
    assert Settings().camera_prior == "none"
    monkeypatch.setenv("SHAPEMINER_CAMERA_PRIOR", "tilted")
    with pytest.raises(ValidationError, match="valid: none, upright"):
        Settings()


def test_an_invalid_value_is_named_by_its_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    """A user sets ``SHAPEMINER_*`` variables, so the error names those (not pydantic's field names), with the
    value given, every failing one at once, and a URL's credentials masked."""
    monkeypatch.setenv("SHAPEMINER_ACCEPT_MAX_LOSS", "abc")
    monkeypatch.setenv("SHAPEMINER_STORE_URL", "ftp://alice:hunter2@files.example/x")
    with pytest.raises(ConfigError) as e:
        read_settings()
    msg = str(e.value)
    assert msg.startswith("invalid settings: ")
    assert "SHAPEMINER_ACCEPT_MAX_LOSS='abc': Input should be a valid number" in msg
    assert "SHAPEMINER_STORE_URL='ftp://alice:***@files.example/x': " in msg and "hunter2" not in msg
    assert "accept_max_loss" not in msg and "Value error" not in msg
    monkeypatch.delenv("SHAPEMINER_ACCEPT_MAX_LOSS")
    monkeypatch.delenv("SHAPEMINER_STORE_URL")
    monkeypatch.setenv("SHAPEMINER_HEARTBEAT_S", "100")  # a check across two settings names both
    with pytest.raises(ConfigError, match=r"^invalid settings: SHAPEMINER_HEARTBEAT_TIMEOUT_S \(90\) must be at "
                       r"least twice SHAPEMINER_HEARTBEAT_S \(100\)"):  # fmt: skip
        read_settings()


def test_mask_url_credentials() -> None:
    assert mask_url_credentials("postgresql://a:b@h:5432/d") == "postgresql://a:***@h:5432/d"
    assert mask_url_credentials("sqlite:///x.db") == "sqlite:///x.db"
    assert mask_url_credentials("postgresql://a@h/d") == "postgresql://a@h/d"  # a role name, not a secret
    assert mask_url_credentials("https://ghp_tok3n@knn.example/knn") == "https://***@knn.example/knn"
    assert mask_url_credentials("tls://u:p@sched:8786") == "tls://u:***@sched:8786"
    assert (
        mask_url_credentials("https://k.example/knn?index=laion&api_key=abc&X-Amz-Signature=de")
        == "https://k.example/knn?index=laion&api_key=***&X-Amz-Signature=***"
    )
    for plain in ("https://knn.example/knn?index=laion", "file://shapeminer-data/store", "tcp://h:8786", "user@host"):
        assert not url_has_credentials(plain) and mask_url_credentials(plain) == plain
    for secret in ("postgresql+psycopg://u:pw@h/d", "https://tok@h/", "https://h/?token=t", "tcp://:pw@h:1"):
        assert url_has_credentials(secret)


def test_every_url_with_credentials_is_a_secret(monkeypatch: pytest.MonkeyPatch) -> None:
    """A password in the catalogue URL, a token in the kNN endpoint or the Dask address: left out of the
    stored snapshot (names listed, values nowhere), masked when shown, read back from a worker's environment."""
    for k in list(__import__("os").environ):
        if k.startswith("SHAPEMINER_"):
            monkeypatch.delenv(k)
    values = {"database_url": "postgresql+psycopg://shapeminer:hunter2-db@db:5432/shapeminer",
              "knn_endpoint": "https://knn.example/knn-service?token=hunter2-knn",
              "dask_address": "tls://hunter2-dask@scheduler:8786"}  # fmt: skip
    st = Settings(**values, s3_secret_access_key="hunter2-s3", api_token="hunter2-token-0123456789")
    assert st.secret_fields() == {*values, "s3_secret_access_key", "api_token"}
    params = st.without_secrets()
    assert "hunter2" not in __import__("json").dumps(params) and "hunter2" not in str(st.masked())
    assert params[SECRETS_KEY] == sorted(st.secret_fields()) and not set(values) & set(params)
    # without secrets nothing is listed, and unset secret fields are left out rather than stored as null
    plain = Settings(database_url="sqlite:///x.db").without_secrets()
    assert plain[SECRETS_KEY] == [] and "api_token" not in plain and plain["database_url"] == "sqlite:///x.db"
    # a worker whose environment lacks them is told which variables to set, instead of a silent default
    with pytest.raises(ConfigError, match=r"SHAPEMINER_API_TOKEN, SHAPEMINER_DASK_ADDRESS, SHAPEMINER_DATABASE_URL"):
        Settings.from_params(params)
    for k, v in {**values, "s3_secret_access_key": "hunter2-s3", "api_token": "hunter2-token-0123456789"}.items():
        monkeypatch.setenv(f"SHAPEMINER_{k.upper()}", v)
    back = Settings.from_params(params)
    assert back.model_dump() == st.model_dump()


def test_startup_problems_refuse_placeholders_and_short_tokens() -> None:
    assert Settings(api_token=None).startup_problems() == []
    assert Settings(api_token="a" * 32).startup_problems() == []
    assert "placeholder" in Settings(api_token="CHANGE_ME").startup_problems()[0]
    assert "shorter than 16" in Settings(api_token="tok-123").startup_problems()[0]
    bad = Settings(database_url="postgresql+psycopg://u:CHANGE_ME@db/d", s3_secret_access_key="change-me")
    names = [p.split()[0] for p in bad.startup_problems()]
    assert names == ["SHAPEMINER_DATABASE_URL", "SHAPEMINER_S3_SECRET_ACCESS_KEY"]


def test_service_settings(monkeypatch: pytest.MonkeyPatch) -> None:
    for k in list(__import__("os").environ):
        if k.startswith("SHAPEMINER_"):
            monkeypatch.delenv(k)
    s = Settings()
    assert s.api_token is None and s.cors_origin_list() == [] and (s.serve_host, s.serve_port) == ("127.0.0.1", 8000)
    assert s.run_launcher == "auto"
    monkeypatch.setenv("SHAPEMINER_API_TOKEN", "tok-123")
    monkeypatch.setenv("SHAPEMINER_CORS_ORIGINS", "https://a.example, https://b.example")
    monkeypatch.setenv("SHAPEMINER_SERVE_PORT", "9001")
    s = Settings()
    assert s.api_token is not None and s.api_token.get_secret_value() == "tok-123"
    assert s.masked()["api_token"] == "********" and "tok-123" not in repr(s) and "tok-123" not in str(s.masked())
    assert s.cors_origin_list() == ["https://a.example", "https://b.example"] and s.serve_port == 9001
    monkeypatch.setenv("SHAPEMINER_SERVE_PORT", "70000")
    with pytest.raises(ValidationError):
        Settings()
