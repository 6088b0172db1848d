"""Deployment files stay true to the code: prefect.yaml through Prefect's own loader, the Docker files
and the compose file against the package (no Docker engine runs on these machines)."""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import yaml
from prefect.flows import Flow

from miner_core.settings import Settings

ROOT = Path(__file__).parents[1]


def test_prefect_yaml_loads_and_points_at_real_flows() -> None:
    from prefect.cli.deploy._config import _load_deploy_configs_and_actions
    from prefect.cli.deploy._models import PrefectYamlModel
    from rich.console import Console

    path = ROOT / "deploy" / "prefect.yaml"
    PrefectYamlModel.model_validate(yaml.safe_load(path.read_text()))  # strict: raises on a bad field
    configs, actions = _load_deploy_configs_and_actions(path, console=Console(quiet=True))
    assert {c["name"] for c in configs} == {"mine-prompt-chair", "mine-prompt-godzilla", "mine-folder"}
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
    assert services["api"]["command"][:3] == ["serve", "--host", "0.0.0.0"] and "8000:8000" in services["api"]["ports"]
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
