"""Deployment files stay true to the code: prefect.yaml through Prefect's own loader, the Docker files
and the compose file against the package (no Docker engine runs on these machines)."""

from __future__ import annotations

import importlib
import inspect
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args
from unittest import mock

import yaml
from packaging.requirements import Requirement
from prefect.flows import Flow
from pydantic import SecretStr

from miner_core.settings import DEFAULT_DATA_DIR, Settings, is_placeholder, url_has_credentials

ROOT = Path(__file__).parents[1]


def test_prefect_yaml_loads_and_points_at_real_flows() -> None:
    from prefect.cli.deploy._config import _load_deploy_configs_and_actions
    from prefect.cli.deploy._models import PrefectYamlModel
    from rich.console import Console

    path = ROOT / "deploy" / "prefect.yaml"
    PrefectYamlModel.model_validate(yaml.safe_load(path.read_text()))  # strict: raises on a bad field
    configs, actions = _load_deploy_configs_and_actions(path, console=Console(quiet=True))
    assert {c["name"] for c in configs} == {"mine-prompt-chair", "mine-prompt-godzilla", "mine-prompt", "mine-folder"}
    assert actions["pull"]
    pools = set()
    for c in configs:
        module, attr = c["entrypoint"].split(":")
        fl = getattr(importlib.import_module(module.removesuffix(".py").replace("/", ".")), attr)
        assert isinstance(fl, Flow)
        params = inspect.signature(fl.fn).parameters
        assert set(c.get("parameters", {})) <= set(params), c["name"]
        pools.add(c["work_pool"]["name"])
        for sch in c.get("schedules", []):
            assert re.fullmatch(r"[\d*/,-]+( [\d*/,-]+){4}", sch["cron"])
    assert pools == {"cpu", "gpu"}


# the sources that answer today without a key or a server of the operator's own (the public LAION kNN service
# has been down since 2024, rom1504/clip-retrieval issues 379 and 402; clip-retrieval and captions need an
# endpoint or an index the operator provides)
ANSWERING_WITHOUT_SETUP = {"wikimedia", "openverse"}


def test_every_schedule_draws_on_sources_that_answer_without_setup() -> None:
    from miner_core.acquire.mix import parse_source_mix

    configs = yaml.safe_load((ROOT / "deploy" / "prefect.yaml").read_text())["deployments"]
    scheduled = [c for c in configs if c.get("schedules")]
    assert scheduled
    for c in scheduled:
        params = c["parameters"]
        source = params.get("source") or Settings.model_fields["prompt_source"].default
        quotas = parse_source_mix(source, params.get("num_images", 200))  # every name registered
        assert {q.source for q in quotas} <= ANSWERING_WITHOUT_SETUP, (c["name"], source)
        assert sum(q.images for q in quotas) >= params.get("num_images", 200) * 0.5


def test_env_example_names_real_settings() -> None:
    fields = {f"SHAPEMINER_{name.upper()}" for name in Settings.model_fields}
    lines = (ROOT / "deploy" / "shapeminer.env.example").read_text().splitlines()
    keys = [ln.split("=", 1)[0] for ln in lines if ln.strip() and not ln.startswith("#")]
    assert keys and set(keys) <= fields, set(keys) - fields


def test_docker_files_match_the_package() -> None:
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert 'shapeminer = "flows.cli:main"' in pyproject
    for name in ("Dockerfile.cpu", "Dockerfile.gpu"):
        text = (ROOT / "docker" / name).read_text()
        assert "torch==2.13.0" in text  # the version the project is tested with
        for src in re.findall(r"^COPY (?!--from)(\S+)", text, flags=re.M):
            assert (ROOT / src).exists(), (name, src)
    # the image vendors the same 3D viewer as `make vendor`
    make_version = re.search(r"^MODEL_VIEWER_VERSION \?= (\S+)", (ROOT / "Makefile").read_text(), flags=re.M)
    assert (
        make_version and f"@google/model-viewer@{make_version.group(1)}" in (ROOT / "docker/Dockerfile.cpu").read_text()
    )
    compose = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())
    services = compose["services"]
    assert {"db", "prefect-db", "prefect", "minio", "worker-cpu", "migrate"} <= set(services)
    assert services["migrate"]["command"] == ["db", "upgrade"]
    assert services["api"]["command"][:3] == ["serve", "--host", "0.0.0.0"]
    assert [_port(interpolate(p, {}))[1:] for p in services["api"]["ports"]] == [("8000", "8000")]
    # the Prefect server has its own database, not the catalogue's
    assert "prefect-db" in services["prefect"]["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"]
    for svc in services.values():
        build = svc.get("build")
        if build:
            assert (ROOT / "docker" / build["context"] / build["dockerfile"]).is_file()
        for env_file in [svc["env_file"]] if isinstance(svc.get("env_file"), str) else svc.get("env_file", []):
            assert (ROOT / "docker" / env_file).is_file()


def test_images_and_install_fetch_the_default_models() -> None:
    """Both images fetch the default models at build time into the weights folder the env example names; the
    Makefile's install does the same through the per-user cache."""
    env = dict(
        ln.split("=", 1)
        for ln in (ROOT / "deploy" / "shapeminer.env.example").read_text().splitlines()
        if ln.strip() and not ln.startswith("#")
    )
    from miner_core.settings import Settings

    defaults = Settings.model_fields
    assert env["SHAPEMINER_BACKBONE"] == defaults["backbone"].default
    assert env["SHAPEMINER_MASK_METHOD"] == defaults["mask_method"].default
    for name in ("Dockerfile.cpu", "Dockerfile.gpu"):
        text = (ROOT / "docker" / name).read_text()
        assert f"ENV SHAPEMINER_WEIGHTS_DIR={env['SHAPEMINER_WEIGHTS_DIR']}" in text, name
        assert re.search(r"^RUN .*shapeminer models fetch", text, flags=re.M), name
    make = (ROOT / "Makefile").read_text()
    assert re.search(r"^install: .*\bmodels\b", make, flags=re.M)
    assert re.search(r"^\t\$\(BIN\)/shapeminer models fetch --keep-going$", make, flags=re.M)


# --- the compose deployment is closed by default ------------------------------------------------------------
# No Docker engine (nor the compose plugin) runs here, so `docker compose config` cannot check the file: the
# tests below apply compose's own interpolation rules (${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?err},
# ${VAR?err}, ${VAR:+alt}, ${VAR+alt}, $VAR, $$) to the parsed YAML themselves.

COMPOSE = ROOT / "docker" / "compose.yaml"
ENV_EXAMPLE = ROOT / "deploy" / "shapeminer.env.example"
# names of variables and settings that hold a secret: each must be required from the environment
SECRET_NAME = re.compile(r"PASSWORD|SECRET|TOKEN|AUTH_STRING", re.IGNORECASE)
_REF = re.compile(r"\$(?:(?P<escaped>\$)|\{(?P<braced>[^}]*)\}|(?P<plain>[A-Za-z_][A-Za-z0-9_]*))")
_EXPR = re.compile(r"(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?+])(?P<arg>.*))?", re.DOTALL)
_REQUIRED = re.compile(r"\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*):\?(?P<msg>[^}]+)\}")


class MissingVariable(Exception):
    """A ${VAR:?message} (or ${VAR?message}) whose variable is not set: compose refuses to start."""


def interpolate(value: str, env: dict[str, str]) -> str:
    """``value`` after compose's variable interpolation with the environment ``env``."""

    def sub(m: re.Match[str]) -> str:
        if m.group("escaped"):
            return "$"
        if m.group("plain"):
            return env.get(m.group("plain"), "")
        e = _EXPR.fullmatch(m.group("braced"))
        assert e, f"bad interpolation {m.group(0)!r}"
        name, op, arg = e.group("name"), e.group("op"), e.group("arg") or ""
        is_set, non_empty = name in env, bool(env.get(name))
        if op is None:
            return env.get(name, "")
        if op in (":-", "-"):
            return env[name] if (non_empty if op == ":-" else is_set) else arg
        if op in (":?", "?"):
            if not (non_empty if op == ":?" else is_set):
                raise MissingVariable(f"{name}: {arg}")
            return env[name]
        return arg if (non_empty if op == ":+" else is_set) else ""  # :+ and +

    return _REF.sub(sub, value)


def interpolate_all(doc: Any, env: dict[str, str]) -> Any:
    """Every string value of a parsed compose document interpolated (compose leaves the keys alone)."""
    if isinstance(doc, dict):
        return {k: interpolate_all(v, env) for k, v in doc.items()}
    if isinstance(doc, list):
        return [interpolate_all(v, env) for v in doc]
    return interpolate(doc, env) if isinstance(doc, str) else doc


def _strings(doc: Any) -> Iterator[str]:
    if isinstance(doc, dict):
        for v in doc.values():
            yield from _strings(v)
    elif isinstance(doc, list):
        for v in doc:
            yield from _strings(v)
    elif isinstance(doc, str):
        yield doc


def _compose() -> dict[str, Any]:
    return yaml.safe_load(COMPOSE.read_text())


def _env(svc: dict[str, Any]) -> dict[str, str]:
    """A service's ``environment:`` (mapping or list form) as a mapping."""
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


def _env_example() -> dict[str, str]:
    lines = ENV_EXAMPLE.read_text().splitlines()
    return dict(ln.split("=", 1) for ln in lines if ln.strip() and not ln.startswith("#"))


def _port(mapping: Any) -> tuple[str | None, str, str]:
    """(host IP or None, published port, container port) of a ``ports:`` entry, short or long syntax."""
    if isinstance(mapping, dict):
        ip = mapping.get("host_ip")
        return (str(ip) if ip is not None else None, str(mapping.get("published", "")), str(mapping["target"]))
    text = str(mapping).split("/", 1)[0]
    if text.startswith("["):  # [IPv6]:HOST:CONTAINER
        ip, _, rest = text[1:].partition("]:")
        host, _, container = rest.partition(":")
        return ip, host, container
    parts = text.split(":")
    if len(parts) == 3:
        return parts[0], parts[1], parts[2]
    return None, parts[0] if len(parts) == 2 else "", parts[-1]  # no host IP: every interface


def _required_env() -> dict[str, str]:
    """A value for every variable the compose file requires (${VAR:?}), as an operator's docker/.env has."""
    names = {m.group("name") for m in _REQUIRED.finditer(COMPOSE.read_text())}
    return {n: f"{n.lower()}-0123456789abcdef0123456789abcdef" for n in names}


def _published(env: dict[str, str]) -> dict[tuple[str, str], str | None]:
    """(service, container port) -> host IP of every published port, interpolated with ``env``."""
    out = {}
    for name, svc in _compose()["services"].items():
        assert svc.get("network_mode") != "host", name  # would publish every port on every interface
        for mapping in svc.get("ports", []):
            ip, _, container = _port(interpolate_all(mapping, env))
            out[(name, container)] = ip
    return out


def test_compose_publishes_every_port_on_loopback_by_default() -> None:
    """With an empty environment (no opt-in) every published port binds 127.0.0.1 -- a mapping without a host
    IP (``"4200:4200"``) binds every interface and fails."""
    published = _published({})
    assert {("prefect", "4200"), ("api", "8000"), ("minio", "9000")} <= set(published), published
    assert all(ip == "127.0.0.1" for ip in published.values()), published
    # the opt-in is one documented variable, and MinIO's console stays on loopback whatever it says
    opened = _published({"SHAPEMINER_PUBLISH_ADDR": "0.0.0.0"})
    assert opened.pop(("minio", "9001"), "127.0.0.1") == "127.0.0.1"
    assert set(opened.values()) == {"0.0.0.0"}, opened
    assert "SHAPEMINER_PUBLISH_ADDR" in (ROOT / "docker" / "README.md").read_text()


def test_compose_requires_every_secret_and_ships_none() -> None:
    text = COMPOSE.read_text()
    compose = _compose()
    assert not re.search(r"change[_-]?me|replace[_-]?me", text, re.IGNORECASE)
    assert not any(is_placeholder(s) for s in _strings(compose))
    # a secret variable is required (${VAR:?message}), never given a default or left optional
    for m in _REF.finditer(text):
        e = _EXPR.fullmatch(m.group("braced") or m.group("plain") or "")
        if e and SECRET_NAME.search(e.group("name")):
            assert e.group("op") == ":?" and e.group("arg"), m.group(0)
    for name, svc in compose["services"].items():
        for key, value in _env(svc).items():
            if SECRET_NAME.search(key):  # POSTGRES_PASSWORD, SHAPEMINER_API_TOKEN, *_AUTH_STRING, ...
                assert _REQUIRED.fullmatch(value), (name, key, value)
            for cred in re.finditer(r"://[^:/@\s]+:(?P<pw>[^@\s]+)@", value):  # a password in a URL
                assert _REQUIRED.fullmatch(cred.group("pw")), (name, key, value)
    # compose refuses to start without them, and starts with them
    required = set(_required_env())
    assert {
        "CATALOGUE_DB_PASSWORD", "PREFECT_DB_PASSWORD", "MINIO_ROOT_PASSWORD", "PREFECT_AUTH_STRING",
        "API_S3_SECRET_KEY", "WORKER_S3_SECRET_KEY", "SHAPEMINER_API_TOKEN",
    } <= required  # fmt: skip
    try:
        interpolate_all(compose, {})
        raise AssertionError("the compose file starts with no secret set")
    except MissingVariable:
        pass
    resolved = interpolate_all(compose, _required_env())["services"]
    assert _env(resolved["db"])["POSTGRES_PASSWORD"] == _required_env()["CATALOGUE_DB_PASSWORD"]
    # the README says how to create them (and the opt-in above); every one of them is documented
    readme = (ROOT / "docker" / "README.md").read_text()
    assert "openssl rand -hex 32" in readme and "docker/.env" in readme
    assert all(n in readme for n in required), required - {n for n in required if n in readme}


def test_compose_prefect_api_needs_basic_auth() -> None:
    """The Prefect server requires basic auth, and each of its clients in the compose file sends it; the
    setting names are the installed Prefect's own (checked through its settings model)."""
    from prefect.settings import Settings as PrefectSettings

    services = _compose()["services"]
    server = _env(services["prefect"])["PREFECT_SERVER_API_AUTH_STRING"]
    assert _REQUIRED.fullmatch(server)
    for client in ("worker-cpu", "api"):
        env = _env(services[client])
        assert env["PREFECT_API_AUTH_STRING"] == server and env["PREFECT_API_URL"] == "http://prefect:4200/api"
    # what the server and a client each get, through Prefect's own settings model
    server_env, client_env = (interpolate_all(_env(services[n]), _required_env()) for n in ("prefect", "api"))
    prefect_env = {
        "PREFECT_SERVER_API_AUTH_STRING": server_env["PREFECT_SERVER_API_AUTH_STRING"],
        "PREFECT_API_DATABASE_CONNECTION_URL": server_env["PREFECT_API_DATABASE_CONNECTION_URL"],
        "PREFECT_API_AUTH_STRING": client_env["PREFECT_API_AUTH_STRING"],
    }
    with mock.patch.dict(os.environ, prefect_env):
        ps = PrefectSettings()
    assert ps.server.api.auth_string is not None and ps.api.auth_string is not None
    assert ps.server.api.auth_string.get_secret_value() == _required_env()["PREFECT_AUTH_STRING"]
    assert ps.api.auth_string.get_secret_value() == _required_env()["PREFECT_AUTH_STRING"]
    assert ps.server.database.connection_url is not None
    assert "@prefect-db:5432/" in ps.server.database.connection_url.get_secret_value()


_PINNED_TAG = re.compile(r"v?\d+\.\d+(\.\d+)*([-.]\S+)?|RELEASE\.\d{4}-\d\d-\d\dT\d\d-\d\d-\d\dZ")


def _tag(image: str) -> str:
    name = image.split("@", 1)[0]
    last = name.rsplit("/", 1)[-1]
    return last.split(":", 1)[1] if ":" in last else ""


def test_every_image_is_pinned() -> None:
    """No ``latest``, no missing or floating tag (``postgres:16``, ``python:3.11-slim``): a version tag in the
    compose file, a full X.Y.Z version in the Dockerfiles' FROM lines; the Prefect image is the project's."""
    services = _compose()["services"]
    images = {name: svc["image"] for name, svc in services.items() if "image" in svc}
    for name, image in images.items():
        assert "$" not in image, (name, image)
        assert _PINNED_TAG.fullmatch(_tag(image)), (name, image)
    assert {"db", "prefect-db", "prefect", "minio", "minio-init"} <= set(images)
    for name in ("Dockerfile.cpu", "Dockerfile.gpu"):
        text = (ROOT / "docker" / name).read_text()
        stages = set(re.findall(r"^FROM\s+\S+\s+AS\s+(\S+)", text, flags=re.M | re.I))
        bases = [b for b in re.findall(r"^FROM\s+(?:--\S+\s+)*(\S+)", text, flags=re.M) if b not in stages]
        assert bases
        for base in bases:
            assert re.match(r"\d+\.\d+\.\d+", _tag(base)), (name, base)
    # the Prefect server is the version deploy/prefect.yaml names, inside pyproject's prefect pin
    version = _tag(images["prefect"]).split("-", 1)[0]
    assert yaml.safe_load((ROOT / "deploy" / "prefect.yaml").read_text())["prefect-version"] == version
    pin = re.search(r'"(prefect[><=~!][^"]*)"', (ROOT / "pyproject.toml").read_text())
    assert pin and Requirement(pin.group(1)).specifier.contains(version), pin


def test_service_and_workers_use_scoped_store_keys() -> None:
    """MinIO's root credentials reach only MinIO and its one-shot init; the service reads with a read-only key
    and the worker writes with a read-write key, both limited to the store's bucket and created by
    minio-init before either starts."""
    services = _compose()["services"]
    example = _env_example()
    assert not any(k.startswith("MINIO_ROOT") for k in example)
    for name, svc in services.items():
        if name in ("minio", "minio-init"):
            continue
        env = _env(svc)
        assert not any(k.startswith("MINIO_ROOT") or "MINIO_ROOT" in v for k, v in env.items()), name
    api, worker, init = _env(services["api"]), _env(services["worker-cpu"]), _env(services["minio-init"])
    assert api["SHAPEMINER_S3_ACCESS_KEY_ID"] == init["API_S3_ACCESS_KEY"]
    assert worker["SHAPEMINER_S3_ACCESS_KEY_ID"] == init["WORKER_S3_ACCESS_KEY"]
    assert api["SHAPEMINER_S3_ACCESS_KEY_ID"] != worker["SHAPEMINER_S3_ACCESS_KEY_ID"]
    assert api["SHAPEMINER_S3_SECRET_ACCESS_KEY"] == init["API_S3_SECRET_KEY"]
    assert worker["SHAPEMINER_S3_SECRET_ACCESS_KEY"] == init["WORKER_S3_SECRET_KEY"]
    assert api["SHAPEMINER_S3_SECRET_ACCESS_KEY"] != worker["SHAPEMINER_S3_SECRET_ACCESS_KEY"]
    assert init["MINIO_ROOT_PASSWORD"] == _env(services["minio"])["MINIO_ROOT_PASSWORD"]
    assert services["minio-init"]["image"].startswith("minio/mc:")
    assert api.get("SHAPEMINER_RUN_LAUNCHER") == "prefect"  # runs on the workers, not in the read-only service
    for name in ("api", "worker-cpu"):
        assert services[name]["depends_on"]["minio-init"] == {"condition": "service_completed_successfully"}
    # every service on the env example overrides the example's blank or placeholder secrets it needs
    for name in ("api", "worker-cpu", "migrate"):
        assert _REQUIRED.search(_env(services[name])["SHAPEMINER_DATABASE_URL"]), name
    assert _REQUIRED.fullmatch(api["SHAPEMINER_API_TOKEN"])

    # the init script: mounted where the entrypoint runs it, each user attached to its own policy file
    mount = next(v for v in services["minio-init"]["volumes"] if v.endswith(":ro"))
    src, dst, _ = mount.split(":")
    entry = services["minio-init"]["entrypoint"]
    assert entry[-1].startswith(dst + "/")
    script_path = ROOT / "docker" / src / entry[-1][len(dst) + 1 :]
    script = script_path.read_text()
    policies = dict(re.findall(r'^mc admin policy create store (\S+) "\$here/(\S+)"$', script, flags=re.M))
    attached = {user: policy for policy, user in re.findall(r'^attach (\S+) "\$(\w+)"$', script, flags=re.M)}
    read_policy = policies[attached["API_S3_ACCESS_KEY"]]
    write_policy = policies[attached["WORKER_S3_ACCESS_KEY"]]
    bucket = init["SHAPEMINER_BUCKET"]
    assert example["SHAPEMINER_STORE_URL"].startswith(f"s3://{bucket}/")
    actions = {}
    for kind, fname in (("read", read_policy), ("write", write_policy)):
        doc = json.loads((script_path.parent / fname).read_text())
        acts: set[str] = set()
        for st in doc["Statement"]:
            assert st["Effect"] == "Allow"
            for res in st["Resource"]:
                assert res in (f"arn:aws:s3:::{bucket}", f"arn:aws:s3:::{bucket}/*"), (fname, res)
            assert not any("*" in a for a in st["Action"]), (fname, st["Action"])
            acts |= set(st["Action"])
        actions[kind] = acts
    assert {"s3:GetObject", "s3:ListBucket"} <= actions["read"]
    assert not any(a.startswith(("s3:Put", "s3:Delete", "s3:Abort")) for a in actions["read"]), actions["read"]
    assert {"s3:GetObject", "s3:PutObject", "s3:DeleteObject", "s3:ListBucket"} <= actions["write"]


def test_dockerfiles_end_as_a_non_root_user() -> None:
    """Both images switch to a created, unprivileged user after their last build step; the data folder it
    writes is its own, the weights stay read-only to it."""
    for name in ("Dockerfile.cpu", "Dockerfile.gpu"):
        text = (ROOT / "docker" / name).read_text()
        final = text[[m.start() for m in re.finditer(r"^FROM ", text, flags=re.M)][-1] :]
        instructions = [ln.split()[0].upper() for ln in final.splitlines() if ln.strip() and ln[0].isalpha()]
        users = re.findall(r"^USER\s+(\S+)", final, flags=re.M)
        assert users, name
        user = users[-1]
        uid, _, gid = user.partition(":")
        assert uid not in ("root", "0") and gid not in ("root", "0"), (name, user)
        last_user = len(instructions) - 1 - instructions[::-1].index("USER")
        assert not {"RUN", "COPY", "ADD", "USER"} & set(instructions[last_user + 1 :]), (name, instructions)
        assert re.search(rf"useradd [^\n]*--uid {uid}\b", final), name  # a user that exists, with that UID
        workdir = re.findall(r"^WORKDIR\s+(\S+)", final, flags=re.M)[-1]
        data_dir = f"{workdir}/{DEFAULT_DATA_DIR}"
        assert re.search(rf"install -d -o {uid} -g {gid or uid} [^\n]*{re.escape(data_dir)}\b", final), name
        assert not re.search(r"chown[^\n]*/opt/shapeminer/weights", final), name


def test_env_example_ships_no_usable_secret() -> None:
    """Every credential of the env example is blank or a placeholder ``shapeminer serve`` refuses (such as
    ``<password>``), never a value someone could deploy: not the old ``CHANGE_ME`` (which the old compose
    file set as MinIO's and PostgreSQL's real passwords), not a store user."""
    example = _env_example()
    fields = Settings.model_fields
    checked = set()
    for key, value in example.items():
        field = key.removeprefix("SHAPEMINER_").lower()
        typed = SecretStr in (fields[field].annotation, *get_args(fields[field].annotation))
        credential = typed or field == "s3_access_key_id" or url_has_credentials(value)
        if not credential:
            continue
        checked.add(field)
        if value == "":
            continue
        st = Settings(**{field: value})
        assert st.startup_problems(), (key, value)  # a placeholder the service refuses
    assert {"database_url", "s3_access_key_id", "s3_secret_access_key", "api_token"} <= checked, checked
    assert not re.search(r"change[_-]?me", ENV_EXAMPLE.read_text(), re.IGNORECASE)
    # and the example as a whole: a service started on it refuses to start or has writes disabled
    st = Settings(**{k.removeprefix("SHAPEMINER_").lower(): v for k, v in example.items()})
    assert st.startup_problems() or not (st.api_token and st.api_token.get_secret_value())
