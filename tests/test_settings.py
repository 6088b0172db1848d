"""Settings: embedded defaults, env prefix, validation, masking."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from miner_core.settings import Settings, mask_url_password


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


def test_mask_url_password() -> None:
    assert mask_url_password("postgresql://a:b@h:5432/d") == "postgresql://a:***@h:5432/d"
    assert mask_url_password("sqlite:///x.db") == "sqlite:///x.db"
    assert mask_url_password("postgresql://a@h/d") == "postgresql://a@h/d"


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
