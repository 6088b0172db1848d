"""``shapeminer doctor``: the resolved settings and a check of each one that can be checked."""

from __future__ import annotations

import os
import uuid
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from miner_core.errors import ShapeMinerError, UnknownNameError
from miner_core.features.weights import find_weights, missing_weights_message
from miner_core.settings import Settings, mask_url_credentials

OK, WARN, FAIL = "ok", "warn", "fail"


@dataclass(frozen=True)
class Check:
    """One line of the doctor's report: what was checked, its status (ok / warn / fail) and detail."""

    name: str
    status: str
    detail: str


def check_database(url: str) -> Check:
    """Connect and run ``SELECT 1`` (a SQLite file's folder is created first), then compare the catalogue's
    migration revision with the code's (behind it is a warning: run ``shapeminer db upgrade``)."""
    from miner_core.catalogue.db import CatalogueError, check_reachable, current_revision, head_revision, make_engine

    shown = mask_url_credentials(url)
    try:
        engine = make_engine(url)
        check_reachable(engine)
        rev = current_revision(engine)
        engine.dispose()
    except CatalogueError as e:
        return Check("database", FAIL, str(e).replace("database unreachable", "cannot connect"))
    except Exception as e:  # a driver missing, a malformed option
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        return Check("database", FAIL, f"{shown}: cannot connect ({msg})")
    if rev != head_revision():
        where = f"{shown}: reachable; catalogue at revision {rev or 'none'}, code at {head_revision()}"
        if url.startswith("sqlite"):
            return Check("database", OK, f"{where}; migrations are applied to a SQLite file on first use")
        return Check("database", WARN, f"{where}; run `shapeminer db upgrade`")
    return Check("database", OK, f"{shown}: reachable; catalogue at revision {rev}")


def check_store(s: Settings) -> Check:
    """Write, read back and delete a small object in the configured store."""
    url = s.store_url
    probe = f".doctor-{uuid.uuid4().hex}"
    if url.startswith("file://"):
        root = Path(url[len("file://") :])
        try:
            root.mkdir(parents=True, exist_ok=True)
            p = root / probe
            p.write_bytes(b"ok")
            good = p.read_bytes() == b"ok"
            p.unlink()
        except OSError as e:
            return Check("store", FAIL, f"{url}: not writable ({e.strerror or e})")
        return Check("store", OK if good else FAIL, f"{url}: writable" if good else f"{url}: read-back differs")
    bucket, _, prefix = url[len("s3://") :].partition("/")
    try:
        import boto3
        from botocore.config import Config
    except ImportError:
        return Check("store", FAIL, f"{url}: boto3 is not installed")
    try:
        client = boto3.client(
            "s3",
            endpoint_url=s.s3_endpoint_url,
            region_name=s.s3_region,
            aws_access_key_id=s.s3_access_key_id,
            aws_secret_access_key=s.s3_secret_access_key.get_secret_value() if s.s3_secret_access_key else None,
            config=Config(connect_timeout=5, read_timeout=5, retries={"max_attempts": 1}),
        )
        key = f"{prefix.rstrip('/')}/{probe}" if prefix else probe
        client.put_object(Bucket=bucket, Key=key, Body=b"ok")
        client.delete_object(Bucket=bucket, Key=key)
    except Exception as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        return Check("store", FAIL, f"{url} at {s.s3_endpoint_url or 'AWS'}: not writable ({msg})")
    return Check("store", OK, f"{url}: writable")


def check_device(s: Settings) -> Check:
    """Whether the configured torch device can be used."""
    import torch

    cuda = torch.cuda.is_available()
    if s.device.startswith("cuda") and not cuda:
        return Check("device", FAIL, f"device {s.device!r} configured but CUDA is not available")
    if cuda:
        return Check("device", OK, f"CUDA available ({torch.cuda.get_device_name(0)}); using {s.resolved_device()}")
    return Check("device", OK, f"no CUDA; using cpu (torch {torch.__version__})")


def check_weights(s: Settings) -> Check:
    """Whether the backbone is known and its weights are on disk (missing weights are a warning: the run
    falls back to the weights-free stand-in, or fails when ``strict``)."""
    from miner_core.features.backbones import BACKBONES

    if s.backbone not in BACKBONES:
        return Check("backbone", FAIL, str(UnknownNameError("backbone", s.backbone, BACKBONES.names())))
    if s.backbone == "silhouette":
        return Check("backbone", OK, "silhouette: the weights-free stand-in (no pretrained features)")
    path = find_weights(s.backbone, s.weights_dir)
    if path is None:
        then = "runs will fail (strict)" if s.strict else "runs fall back to the silhouette stand-in"
        return Check("backbone", WARN, f"{missing_weights_message(s.backbone, s.weights_dir)}; {then}")
    return Check("backbone", OK, f"{s.backbone}: weights found at {path}")


def check_masks(s: Settings) -> Check:
    """Whether the mask method is known and, for IS-Net, its ONNX model is on disk."""
    from miner_core.features.masks import MASKERS

    if s.mask_method not in MASKERS:
        return Check("masks", FAIL, str(UnknownNameError("mask method", s.mask_method, MASKERS.names())))
    then = "runs will fail (strict)" if s.strict else "runs fall back to grabcut"
    if s.mask_method == "isnet" and not s.isnet_model.is_file():
        return Check("masks", WARN, f"IS-Net model not found at {s.isnet_model} (set SHAPEMINER_ISNET_MODEL); {then}")
    if s.mask_method == "isnet":
        return Check("masks", OK, f"isnet: {s.isnet_model}")
    pretrained = getattr(MASKERS.get(s.mask_method), "pretrained", None)
    if pretrained is not None:
        from miner_core.pretrained.catalog import MODELS, installed_path

        path = installed_path(pretrained, s.weights_dir)
        if not path.is_file():
            return Check(
                "masks",
                WARN,
                f"{s.mask_method}: not installed at {path} (`shapeminer models fetch {pretrained}`); {then}",
            )
        return Check("masks", OK, f"{s.mask_method} ({MODELS.get(pretrained).licence}): {path}")
    return Check("masks", OK, s.mask_method)


def check_models(s: Settings) -> list[Check]:
    """One line per registered pretrained model: installed or not, its licence and digest. A missing default
    model is a warning (the run falls back); a missing optional one is fine."""
    from miner_core.pretrained.catalog import list_models

    out = []
    for row in list_models(s.weights_dir):
        tag = "default" if row.default else ("opt-in" if row.opt_in else "optional")
        if row.installed:
            out.append(Check(f"model {row.name}", OK, f"installed, {tag}; {row.licence}; sha256 {row.sha256[:12]}"))
        else:
            status = WARN if row.default else OK
            out.append(
                Check(
                    f"model {row.name}",
                    status,
                    f"not installed ({tag}; {row.licence}): `shapeminer models fetch {row.name}`",
                )
            )
    return out


def check_sources(s: Settings) -> list[Check]:
    """One line per configured prompt source (``SHAPEMINER_PROMPT_SOURCE``): one cheap request each. A source
    that does not answer is a warning (prompt runs drawing on it acquire nothing from it)."""
    from miner_core.acquire.health import probe_sources

    try:
        statuses = probe_sources(s)
    except ShapeMinerError as e:  # the mix itself is invalid (an unknown name, a bad quota)
        return [Check("prompt sources", FAIL, str(e))]
    return [Check(f"source {st.name}", OK if st.ok else WARN, st.detail) for st in statuses]


def relative_paths(s: Settings) -> list[str]:
    """The settings whose folders or files are relative (to each process's own working directory): the data
    folder, a SQLite catalogue file and a local-folder store."""
    out = [f"the data folder {s.data_dir}"] if not Path(s.data_dir).is_absolute() else []
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:  # the catalogue's own parser (miner_core.catalogue.db); a bad URL is check_database's to report
        u = make_url(s.database_url)
    except ArgumentError:
        u = None
    if u is not None and u.get_backend_name() == "sqlite" and u.database not in (None, "", ":memory:"):
        if not Path(u.database).is_absolute():  # sqlite:///rel.db, not sqlite:////abs.db
            out.append(f"the catalogue {s.database_url}")
    if s.store_url.startswith("file://") and not s.store_url.startswith("file:///"):
        out.append(f"the store {s.store_url}")
    return out


def check_launcher(s: Settings, environ: Mapping[str, str]) -> Check:
    """Where ``POST /api/runs`` and the ops page's runs go (``SHAPEMINER_RUN_LAUNCHER``; ``auto``: Prefect when
    ``PREFECT_API_URL`` is set). With Prefect a worker runs each flow in its deployment's working directory, so
    relative paths there name other folders than the service's: a warning names them."""
    from miner_core.service.launcher import launcher_name

    name = launcher_name(s.run_launcher, environ)
    if name != "prefect":
        return Check("runs", OK, f"{name}: runs start as background processes on this machine")
    api = environ.get("PREFECT_API_URL") or "PREFECT_API_URL unset"
    rel = relative_paths(s)
    if rel:
        return Check("runs", WARN, f"prefect ({api}): relative to this working directory: {', '.join(rel)}; a "
                     "worker in another one files into another catalogue (give it and this process absolute "
                     "paths)")  # fmt: skip
    return Check("runs", OK, f"prefect ({api}): flow runs of its deployments; give their workers this catalogue "
                 "and store")  # fmt: skip


def run_checks(s: Settings, environ: Mapping[str, str] | None = None) -> list[Check]:
    """All checks, in report order (``environ``: the environment the launcher reads; default this process's)."""
    return [
        check_database(s.database_url),
        check_store(s),
        check_device(s),
        check_weights(s),
        check_masks(s),
        check_launcher(s, os.environ if environ is None else environ),
        *check_models(s),
        *check_sources(s),
    ]


def settings_source(name: str) -> str:
    """'env' when ``SHAPEMINER_<NAME>`` is set, else 'default', or 'data_dir' for the catalogue and the store
    when ``SHAPEMINER_DATA_DIR`` is set and they follow it."""
    named = {k.upper() for k in os.environ}
    if f"SHAPEMINER_{name.upper()}" in named:
        return "env"
    derived = name in ("database_url", "store_url") and "SHAPEMINER_DATA_DIR" in named
    return "data_dir" if derived else "default"
