"""Shape Miner settings: one pydantic-settings model, environment prefix ``SHAPEMINER_``.

Defaults are embedded so that a fresh checkout runs with no configuration: a SQLite catalogue and a
local-folder object store under ``./shapeminer-data/`` (under ``SHAPEMINER_DATA_DIR`` when that is set, so
a service and a Prefect worker that share the data folder share the catalogue too). Production points
``SHAPEMINER_DATABASE_URL`` at PostgreSQL and ``SHAPEMINER_STORE_URL`` at ``s3://bucket/prefix``.
"""

from __future__ import annotations

import os
import re
from functools import lru_cache
from pathlib import Path
from typing import Any, get_args

from pydantic import Field, SecretStr, ValidationInfo, field_validator, model_validator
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
    backbone: str = Field(
        "dinov2_vits14_focus",
        description="Feature backbone by registry name (default: the DINOv2-initialised ViT-S/14 that "
        "`shapeminer models fetch` installs; the silhouette stand-in, logged and recorded, when it is missing).",
    )
    weights_dir: Path = Field(
        DEFAULT_DATA_DIR / "weights", description="Folder of installed models (`shapeminer models fetch`)."
    )
    model_cache: Path | None = Field(
        None,
        description="Per-user download cache of pretrained models, reused after a digest check "
        "(default: $XDG_CACHE_HOME/shapeminer/models or ~/.cache/shapeminer/models).",
    )
    device: str = Field("auto", description="Torch device: auto, cpu, cuda or cuda:N.")
    seed: int = Field(0, description="Seed of every random choice in a run.")
    mask_method: str = Field(
        "u2net",  # miner_core.features.masks.DEFAULT_MASK_METHOD
        description="Foreground masks: u2net | u2netp | isnet | isnet-medium | isnet-small (AGPL-3.0, opt-in) | "
        "saliency | grabcut | provided. u2net was chosen by IoU on real photos and a synthetic world "
        "(benchmarks/real.md); grabcut, logged and recorded, when its model is missing.",
    )
    cutout_masks: bool = Field(
        True,
        description="Take an image's own transparency (a cut-out, a render's alpha: opaque where alpha >= 128) as "
        "its mask instead of computing one; a provided mask folder still wins.",
    )
    isnet_model: Path = Field(
        DEFAULT_DATA_DIR / "weights" / "isnet-general-use.onnx", description="IS-Net ONNX model file."
    )
    download_allow_hosts: str = Field(
        "", description="host:port entries (comma-separated) the downloader may reach although not public."
    )
    download_concurrency: int = Field(16, ge=1, le=256, description="Parallel downloads.")
    download_per_host: int = Field(4, ge=1, le=64, description="Parallel downloads per host.")
    contact: str = Field("shapeminer@example.org", description="Contact in the downloader's User-Agent.")
    prompt_source: str = Field(
        "wikimedia",
        description="Where a prompt run finds its images when none is named: one registered source (wikimedia, "
        "openverse, captions, clip-retrieval) or a mix with a quota each, 'wikimedia:200,openverse:200' (deduplicated "
        "across sources).",
    )
    knn_endpoint: str | None = Field(
        None,
        description="A self-hosted clip-retrieval back end (`clip-retrieval back`), e.g. http://host:1234/knn-service; "
        "required by the clip-retrieval source (the public LAION service is gone).",
    )
    knn_index: str = Field("laion5B-L-14", description="The clip-retrieval back end's index (`indice_name`).")
    wikimedia_endpoint: str = Field(
        "https://commons.wikimedia.org/w/api.php", description="Wikimedia Commons' MediaWiki Action API."
    )
    openverse_endpoint: str = Field(
        "https://api.openverse.org/v1/images/", description="Openverse's image search API (anonymous access)."
    )
    openverse_license_type: str = Field(
        "",
        description="Openverse licence filter (comma-separated license_type values: commercial, modification, "
        "all-cc, all); empty: every licence.",
    )
    caption_index: str = Field(
        "",
        description="Parquet files or folders of them (comma-separated) with url and caption columns, the img2dataset "
        "input layout (COCO, CC3M/CC12M, COYO, DataComp metadata): the captions source searches their captions.",
    )
    caption_index_dir: Path | None = Field(
        None, description="Where the captions source keeps its full-text index (default: <data_dir>/indexes)."
    )
    dask_address: str | None = Field(None, description="Dask scheduler for the mining tasks (tcp://host:8786).")
    accept_max_loss: float = Field(
        0.0677,
        gt=0,
        description="A shape is accepted when its converged reprojection loss is at most this. Chosen on ground "
        "truth by `shapeminer bench --suite threshold` (best F0.5 of accepting shapes with F1 >= 0.5 on held-out "
        "worlds; benchmarks/threshold.md); the paper's 0.4 is on its own loss scale and accepts every shape here.",
    )
    accept_max_disagreeing: float = Field(
        1.0,
        ge=0,
        le=1,
        description="A shape is accepted only when at most this share of its views disagree with the visual hull of "
        "the others under its cameras (more than 20 % of the view's mask unexplained; a mixed cluster or wrong "
        "cameras). 1 turns the check off, the default: on the ladder's worlds no limit beats the loss alone "
        "(benchmarks/profiles/agreement-choice.md).",
    )
    accept_max_asymmetry: float = Field(
        0.0208,
        gt=0,
        description="A shape whose cameras came from co-part keypoints is accepted only when its mesh's asymmetry "
        "about its best mirror plane is at most this (miner_core.recon.symmetry: the mean distance between the "
        "surface and its mirror image, over the bounding-box diagonal; the synthetic world's true meshes give "
        "0.005-0.012). Wrong cameras carve shapes that fit every silhouette but are lopsided. Chosen on worlds 601 "
        "and 602 (best F0.5 of accepting shapes with F1 >= 0.5, benchmarks/profiles/mirror-filter.md); point tracks "
        "and given cameras are not held to it; set it high (e.g. 1) for objects that are not mirror-symmetric.",
    )
    camera_prior: str = Field(
        "upright",
        description="Camera initialisation from keypoints: upright (level cameras around a common up direction; "
        "benchmarks/geometry.md) or none (the paper's Eq. 4 from the orthographic factorization).",
    )
    tracks: str = Field(
        "auto",
        description="Where a cluster's cameras start when no cameras are given: auto (point tracks when they place "
        "at least 6 and a third of the cluster's images, as photographs of one object do, with their cameras kept; "
        "else co-part keypoints; the choice is in each report), copart (the paper's co-part keypoints) or points "
        "(SIFT point tracks and incremental structure from motion; docs/method.md#real-photographs).",
    )
    keypoint_fallback: str = Field(
        "silhouette",
        description="The backbone whose co-part keypoints a cluster falls back to when the run's backbone's give no "
        "cameras (too few parts seen in enough views to factorize), logged and recorded in its report; empty: none, "
        "the cluster is recorded without a shape. The weights-free stand-in reads the silhouettes, so it always has "
        "parts (docs/method.md#the-attribution-ladder).",
    )
    merge_registered: bool = Field(
        True,
        description="Merge the clusters whose images SIFT point tracks register into one rigid reconstruction (one "
        "object's photographs split by viewpoint), and let such a group take in unclustered images "
        "(miner_core/features/rigid_groups.py; docs/method.md#real-photographs).",
    )
    pose_search: bool = Field(
        True,
        description="With upright cameras from keypoints, also let the silhouettes (coherence) settle the depth "
        "reversal and choose each view's pose among its keypoint hypotheses, alternated with bundle adjustment "
        "that keeps the lowest converged loss (benchmarks/geometry.md; about three reconstructions' time).",
    )
    recon_max_side: int = Field(
        160,
        ge=16,
        le=4096,
        description="Resize policy of reconstruction: masks (and cameras, keypoints) are resized so that the longer "
        "side is at most this many pixels (aspect kept); cameras are written in each image's own pixel frame.",
    )
    strict: bool = Field(False, description="Fail instead of falling back (backbone weights or IS-Net model missing).")
    api_token: SecretStr | None = Field(
        None, description="Bearer token of the service's write endpoints (masked in output); unset: writes disabled."
    )
    cors_origins: str = Field("", description="Origins (comma-separated) the service allows by CORS; empty: CORS off.")
    serve_host: str = Field("127.0.0.1", description="Address `shapeminer serve` binds.")
    serve_port: int = Field(8000, ge=1, le=65535, description="TCP port `shapeminer serve` listens on.")
    serve_workers: int = Field(
        1,
        ge=1,
        le=64,
        description="uvicorn worker processes of `shapeminer serve` (each its own interpreter and database pool; "
        "request-latency metrics are then per worker).",
    )
    run_roots: str = Field(
        "",
        description="Folders (comma-separated) under which POST /api/runs may mine a folder (symlinks resolved "
        "before the check); empty: folder runs through the API are refused. The CLI is not limited by it.",
    )
    api_max_runs: int = Field(
        2, ge=1, le=256, description="Runs started through POST /api/runs that may be in progress at once (429 beyond)."
    )
    run_launcher: str = Field(
        "auto",
        description="How POST /api/runs starts a run: auto (prefect when PREFECT_API_URL is set), prefect, subprocess.",
    )
    heartbeat_s: float = Field(
        15.0, gt=0, le=3600, description="Seconds between the heartbeats a running run's flow writes to the catalogue."
    )
    heartbeat_timeout_s: float = Field(
        90.0,
        gt=0,
        le=86400,
        description="A running run whose last heartbeat is older than this many seconds is marked crashed (its flow "
        "process died); keep it several heartbeat intervals.",
    )
    prefect_ui_url: str = Field(
        "",
        description="Base URL of the Prefect UI, for links to a run's flow run (e.g. http://127.0.0.1:4200); empty: "
        "derived from PREFECT_API_URL when that ends in /api, else no link.",
    )
    scheduled_prompts: str = Field(
        "",
        description="The prompts (comma-separated) that schedules mine (deploy/prefect.yaml): the ops page and the "
        "metrics warn when one has not run in 26 h.",
    )

    @model_validator(mode="before")
    @classmethod
    def _catalogue_in_data_dir(cls, data: Any) -> Any:
        """The embedded catalogue and store live in ``data_dir``: without their own setting they are
        ``sqlite:///<data_dir>/catalogue.db`` and ``file://<data_dir>/store``. Otherwise a run filed by a
        process in another working directory (a Prefect worker's ``set_working_directory`` step) would
        land in another catalogue than the service's that queued it, though both name the same data
        folder. The installed models stay where ``weights_dir`` says: they belong to the machine, not to
        the data."""
        if isinstance(data, dict) and data.get("data_dir") not in (None, ""):
            d = Path(data["data_dir"])
            data.setdefault("database_url", f"sqlite:///{d}/catalogue.db")
            data.setdefault("store_url", f"file://{d}/store")
        return data

    @model_validator(mode="after")
    def _check_heartbeat(self) -> Settings:
        if self.heartbeat_timeout_s < 2 * self.heartbeat_s:
            raise ValueError(
                f"SHAPEMINER_HEARTBEAT_TIMEOUT_S ({self.heartbeat_timeout_s:g}) must be at least twice "
                f"SHAPEMINER_HEARTBEAT_S ({self.heartbeat_s:g}): one late beat must not mark a live run crashed"
            )
        return self

    @field_validator("device")
    @classmethod
    def _check_device(cls, v: str) -> str:
        if not _DEVICE_RE.match(v):
            raise ValueError(f"device must be auto, cpu, cuda or cuda:N, got {v!r}")
        return v

    @field_validator("tracks", "camera_prior")
    @classmethod
    def _check_geometry_name(cls, v: str, info: ValidationInfo) -> str:
        """``tracks`` and ``camera_prior`` against their names in :mod:`miner_core.geometry.priors`."""
        from miner_core.errors import InputError
        from miner_core.geometry.priors import check_camera_prior, check_keypoint_source

        check = check_keypoint_source if info.field_name == "tracks" else check_camera_prior
        try:
            return check(v)
        except InputError as e:
            raise ValueError(str(e)) from None

    @field_validator("store_url")
    @classmethod
    def _check_store(cls, v: str) -> str:
        if not (v.startswith("file://") or v.startswith("s3://")):
            raise ValueError(f"store URL must start with file:// or s3://, got {v!r}")
        return v

    def cors_origin_list(self) -> list[str]:
        """The CORS origins as a list (empty: CORS off)."""
        return [o.strip() for o in self.cors_origins.split(",") if o.strip()]

    def secret_fields(self) -> set[str]:
        """Names of the settings that are secrets: every ``SecretStr`` field, and every string setting whose
        value carries credentials (a URL with a user or password, or a credential query parameter such as
        ``?token=``; see :func:`url_has_credentials`) -- ``database_url`` with a password, a ``knn_endpoint``
        or ``dask_address`` with a key in it."""
        out = set()
        for name in type(self).model_fields:
            value = getattr(self, name)
            if isinstance(value, SecretStr) or (isinstance(value, str) and url_has_credentials(value)):  # set ones
                out.add(name)
        return out

    def without_secrets(self) -> dict[str, Any]:
        """The settings as JSON with every secret (:meth:`secret_fields`) left out -- not masked, not null:
        task parameters and run records are stored, and whoever rebuilds the settings (a worker, through
        :meth:`from_params`) must read the secrets from its own environment instead of getting a mask or a
        null over them. ``secrets_from_env`` names what was left out (names only, never values)."""
        secret = self.secret_fields()
        typed = {k for k, f in type(self).model_fields.items() if SecretStr in (f.annotation, *get_args(f.annotation))}
        out = self.model_dump(mode="json", exclude=secret | typed)  # an unset secret is left out too, not null
        out[SECRETS_KEY] = sorted(secret)
        return out

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> Settings:
        """The settings a worker rebuilds from :meth:`without_secrets` output: the given values, and every
        secret that was left out read from this process's environment (``SHAPEMINER_<NAME>``). A secret that
        this environment does not set raises :class:`~miner_core.errors.ConfigError` naming the variable,
        instead of silently falling back to a default (a run filed into the wrong catalogue)."""
        import os

        from miner_core.errors import ConfigError

        given = {k: v for k, v in params.items() if k != SECRETS_KEY}
        env = {k.upper() for k in os.environ}
        missing = [n for n in params.get(SECRETS_KEY, []) if f"SHAPEMINER_{n.upper()}" not in env]
        if missing:
            names = ", ".join(f"SHAPEMINER_{n.upper()}" for n in missing)
            raise ConfigError(f"this worker's environment must set {names} (secrets are not passed in parameters)")
        return cls(**given)

    def startup_problems(self) -> list[str]:
        """What makes these settings unfit to serve with (``shapeminer serve`` refuses to start): an API token
        that is a placeholder or shorter than :data:`MIN_TOKEN_LENGTH` characters, and any setting that
        still holds a placeholder such as ``CHANGE_ME`` (a password in a URL, a secret key)."""
        problems = []
        token = self.api_token.get_secret_value() if self.api_token is not None else None
        if token is not None and token != "":
            if is_placeholder(token):
                problems.append("SHAPEMINER_API_TOKEN is a placeholder; set a random token (openssl rand -hex 32)")
            elif len(token) < MIN_TOKEN_LENGTH:
                problems.append(f"SHAPEMINER_API_TOKEN is shorter than {MIN_TOKEN_LENGTH} characters")
        for name in type(self).model_fields:
            if name == "api_token":
                continue
            value = getattr(self, name)
            raw = value.get_secret_value() if isinstance(value, SecretStr) else value
            if isinstance(raw, str) and is_placeholder(raw):
                problems.append(f"SHAPEMINER_{name.upper()} still holds a placeholder (CHANGE_ME); set a real value")
        return problems

    def mask_options(self, device: str = "cpu") -> dict[str, Any]:
        """What every mask method may need: the IS-Net file, the weights folder, the device."""
        return {"model": self.isnet_model, "weights_dir": self.weights_dir, "device": device}

    def model_cache_dir(self) -> Path:
        """The pretrained-model download cache (:func:`default_cache_dir` when unset)."""
        if self.model_cache is not None:
            return self.model_cache
        return default_cache_dir()

    def resolved_device(self) -> str:
        """The torch device string to use: ``auto`` becomes ``cuda`` when CUDA is present, else ``cpu``."""
        if self.device != "auto":
            return self.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def scheduled_prompt_list(self) -> list[str]:
        """The prompts of :attr:`scheduled_prompts`, stripped, empty entries and repeats left out, in order."""
        return list(dict.fromkeys(p.strip() for p in self.scheduled_prompts.split(",") if p.strip()))

    def prefect_ui_base(self, environ: dict[str, str] | None = None) -> str | None:
        """The Prefect UI's base URL for flow-run links: :attr:`prefect_ui_url`, else ``PREFECT_API_URL`` without
        its ``/api`` suffix (how a Prefect server serves both), else None. Credentials never appear in it."""
        import os

        env = os.environ if environ is None else environ
        base = self.prefect_ui_url or env.get("PREFECT_UI_URL", "")
        if not base:
            api = env.get("PREFECT_API_URL", "").rstrip("/")
            base = api[: -len("/api")] if api.endswith("/api") else ""
        return mask_url_credentials(base.rstrip("/")) or None

    def masked(self) -> dict[str, Any]:
        """Settings as a flat dict with secrets masked (credentials in URLs, secret keys)."""
        out: dict[str, Any] = {}
        for name in type(self).model_fields:
            value = getattr(self, name)
            if isinstance(value, SecretStr):
                out[name] = "********" if value.get_secret_value() else ""
            elif isinstance(value, str):
                out[name] = mask_url_credentials(value)
            elif isinstance(value, Path):
                out[name] = str(value)
            else:
                out[name] = value
        return out


SECRETS_KEY = "secrets_from_env"
MIN_TOKEN_LENGTH = 16
_PLACEHOLDERS = re.compile(r"change[_-]?me|replace[_-]?me|<[^>]*>", re.IGNORECASE)
# a URL's user information (``scheme://userinfo@``) and query parameters whose name says it is a credential
_USERINFO = re.compile(r"(?P<pre>[a-zA-Z][\w+.-]*://)(?P<user>[^:/@?#\s]*)(?::(?P<pw>[^@/?#\s]*))?@")
_SECRET_PARAM = re.compile(
    r"(?P<pre>[?&](?:[\w.-]*(?:password|passwd|pwd|token|secret|api[_-]?key|apikey|access[_-]?key|signature|sig|auth)"
    r"[\w.-]*)=)(?P<val>[^&#\s]*)",
    re.IGNORECASE,
)


_DATABASE_SCHEMES = ("postgres", "mysql", "mariadb", "sqlite", "oracle", "mssql", "cockroachdb")


def _lone_user_is_secret(m: re.Match[str]) -> bool:
    """A user name without a password is a role in a database URL, but a token in ``https://TOKEN@host``."""
    return not m.group("pre").lower().startswith(_DATABASE_SCHEMES)


def url_has_credentials(value: str) -> bool:
    """Whether ``value`` holds a URL with credentials: a password (``user:password@``), a lone token as the
    user (``https://TOKEN@host``; a lone user of a database URL is a role name, not a secret) or a credential
    query parameter (``?token=...``, ``&api_key=...``, ``&X-Amz-Signature=...``)."""
    for m in _USERINFO.finditer(value):
        if m.group("pw") or (m.group("user") and _lone_user_is_secret(m)):
            return True
    return any(m.group("val") for m in _SECRET_PARAM.finditer(value))


def mask_url_credentials(url: str) -> str:
    """``url`` with its credentials masked: ``user:password@`` becomes ``user:***@``, a lone ``token@`` becomes
    ``***@``, and a credential query parameter's value ``***``; other strings unchanged."""

    def userinfo(m: re.Match[str]) -> str:
        if m.group("pw") is not None:
            return f"{m.group('pre')}{m.group('user')}:***@"
        return f"{m.group('pre')}***@" if m.group("user") and _lone_user_is_secret(m) else m.group(0)

    url = _USERINFO.sub(userinfo, url)
    return _SECRET_PARAM.sub(lambda m: f"{m.group('pre')}***" if m.group("val") else m.group(0), url)


def is_placeholder(value: str) -> bool:
    """Whether ``value`` is (or holds) a placeholder of the shipped examples, such as ``CHANGE_ME``."""
    return bool(_PLACEHOLDERS.search(value))


def read_settings() -> Settings:
    """The settings from the environment. A value that does not validate raises
    :class:`~miner_core.errors.ConfigError` naming its variable (``SHAPEMINER_ACCEPT_MAX_LOSS='abc': Input
    should be a valid number``), not pydantic's field name, with a secret's value left out and a URL's
    credentials masked."""
    from pydantic import ValidationError

    from miner_core.errors import ConfigError

    try:
        return Settings()
    except ValidationError as e:
        raise ConfigError(describe_invalid(e)) from None


def describe_invalid(error: Any) -> str:
    """One line for a :class:`pydantic.ValidationError` of :class:`Settings`: each failing variable, the value
    it was given (none for a secret) and why it failed, URL credentials masked in both."""
    fields = Settings.model_fields
    parts = []
    for err in error.errors():
        loc = err.get("loc") or ()
        why = mask_url_credentials(str(err["msg"]).removeprefix("Value error, "))  # a check may echo the value
        if not loc:  # a check across settings (the heartbeat's): its message names their variables
            parts.append(why)
            continue
        f = fields.get(str(loc[0]))
        secret = f is not None and SecretStr in (f.annotation, *get_args(f.annotation))
        given = err.get("input")
        shown = "" if secret or not isinstance(given, str) else f"={mask_url_credentials(given)!r}"
        parts.append(f"SHAPEMINER_{str(loc[0]).upper()}{shown}: {why}")
    return "invalid settings: " + "; ".join(parts)


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process-wide settings, read once from the environment (:func:`read_settings`)."""
    return read_settings()


def default_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/shapeminer/models``, else ``~/.cache/shapeminer/models`` (the setting
    ``SHAPEMINER_MODEL_CACHE`` overrides it: :meth:`Settings.model_cache_dir`)."""
    base = Path(os.environ["XDG_CACHE_HOME"]) if os.environ.get("XDG_CACHE_HOME") else Path.home() / ".cache"
    return base / "shapeminer" / "models"
