"""Shape Miner settings: one pydantic-settings model, environment prefix ``SHAPEMINER_``.

Defaults are embedded so that a fresh checkout runs with no configuration: a SQLite catalogue and a
local-folder object store under ``./shapeminer-data/``. Production points ``SHAPEMINER_DATABASE_URL`` at
PostgreSQL and ``SHAPEMINER_STORE_URL`` at ``s3://bucket/prefix``.
"""

from __future__ import annotations

import re
from functools import lru_cache
from pathlib import Path
from typing import Any

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_DATA_DIR = Path("shapeminer-data")
_DEVICE_RE = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


class Settings(BaseSettings):
    """Resolved configuration. Each field is read from ``SHAPEMINER_<FIELD>`` (case-insensitive)."""

    model_config = SettingsConfigDict(env_prefix="SHAPEMINER_", extra="ignore", env_file=None)

    data_dir: Path = Field(DEFAULT_DATA_DIR, description="Folder for the embedded defaults and run outputs.")
    database_url: str = Field(
        f"sqlite:///{DEFAULT_DATA_DIR}/catalogue.db",
        description="SQLAlchemy URL of the catalogue (SQLite file by default; postgresql+psycopg://... in production).",
    )
    store_url: str = Field(
        f"file://{DEFAULT_DATA_DIR}/store",
        description="Object store for meshes, masks and thumbnails: file://PATH or s3://bucket/prefix.",
    )
    s3_endpoint_url: str | None = Field(None, description="S3-compatible endpoint (MinIO, ...); AWS when unset.")
    s3_region: str | None = Field(None, description="S3 region name.")
    s3_access_key_id: str | None = Field(None, description="S3 access key; the standard AWS chain when unset.")
    s3_secret_access_key: SecretStr | None = Field(None, description="S3 secret key (masked in output).")
    backbone: str = Field("dino_vits8", description="Feature backbone by registry name.")
    weights_dir: Path = Field(DEFAULT_DATA_DIR / "weights", description="Local folder searched for weights.")
    device: str = Field("auto", description="Torch device: auto, cpu, cuda or cuda:N.")
    seed: int = Field(0, description="Seed of every random choice in a run.")
    mask_method: str = Field("isnet", description="Foreground masks: provided | isnet | saliency | grabcut.")
    isnet_model: Path = Field(
        DEFAULT_DATA_DIR / "weights" / "isnet-general-use.onnx", description="IS-Net ONNX model file."
    )
    download_allow_hosts: str = Field(
        "", description="host:port entries (comma-separated) the downloader may reach although not public."
    )
    download_concurrency: int = Field(16, ge=1, le=256, description="Parallel downloads.")
    download_per_host: int = Field(4, ge=1, le=64, description="Parallel downloads per host.")
    contact: str = Field("shapeminer@example.org", description="Contact in the downloader's User-Agent.")
    knn_endpoint: str = Field("https://knn.laion.ai/knn-service", description="clip-retrieval kNN service.")
    dask_address: str | None = Field(None, description="Dask scheduler for the mining tasks (tcp://host:8786).")
    accept_max_loss: float = Field(
        0.4, gt=0, description="A shape is accepted when its converged reprojection loss is at most this."
    )
    strict: bool = Field(False, description="Fail instead of falling back (backbone weights or IS-Net model missing).")

    @field_validator("device")
    @classmethod
    def _check_device(cls, v: str) -> str:
        if not _DEVICE_RE.match(v):
            raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {v!r}")
        return v

    @field_validator("store_url")
    @classmethod
    def _check_store(cls, v: str) -> str:
        if not (v.startswith("file://") or v.startswith("s3://")):
            raise ValueError(f"store URL must start with file:// or s3://, got {v!r}")
        return v

    def resolved_device(self) -> str:
        """The torch device string to use: ``auto`` becomes ``cuda`` when CUDA is present, else ``cpu``."""
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def masked(self) -> dict[str, Any]:
        """Settings as a flat dict with secrets masked (passwords in URLs, secret keys)."""
        out: dict[str, Any] = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if isinstance(value, SecretStr):
                out[name] = "********" if value.get_secret_value() else ""
            elif isinstance(value, str):
                out[name] = mask_url_password(value)
            elif isinstance(value, Path):
                out[name] = str(value)
            else:
                out[name] = value
        return out


def mask_url_password(url: str) -> str:
    """Replace the password of ``scheme://user:password@host`` by ``***``; other strings unchanged."""
    return re.sub(r"(?P<pre>[a-zA-Z][\w+.-]*://[^:/@]*:)[^@/]*@", r"\g<pre>***@", url)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read once from the environment."""
    return Settings()
