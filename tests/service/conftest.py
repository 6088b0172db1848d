"""The service's fixtures: one real mining run per database, filed once per session.

A small synthetic world (3 shapes x 8 views, 64 px, seed 3) is mined through the Prefect flow
(``python -m flows.cli mine``, as tests/flows does) into a SQLite catalogue and, at the same time, into
a PostgreSQL database of its own (not the shared ``postgres_url`` one, which other tests empty), both
with one file store. The API is then tested against what the runs filed.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from miner_core.settings import Settings
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.conftest import PG_ADMIN_URL

TOKEN = "test-token-5d1c-8f3a2e"  # at least 16 characters: create_app refuses shorter tokens
RUN = "svc"


@dataclass
class Mined:
    """One mined catalogue: its database, store, the world it came from, and the CLI environment."""

    backend: str
    database_url: str
    store_url: str
    world: Path
    tmp: Path
    env: dict[str, str]
    summary: dict[str, Any]

    def settings(self, **kw: Any) -> Settings:
        base: dict[str, Any] = {"database_url": self.database_url, "store_url": self.store_url,
                                "data_dir": Path(self.env["SHAPEMINER_DATA_DIR"]), "run_launcher": "subprocess",
                                "run_roots": str(self.world),
                                # no network in tests: /readyz probes the configured prompt sources, and the
                                # captions source with no index answers at once, offline
                                "prompt_source": "captions"}  # fmt: skip
        return Settings(**{**base, **kw})


def _env(tmp: Path, db: str, store: str, tag: str, prefect_env: Callable[[Path], dict[str, str]]) -> dict[str, str]:
    return {
        **prefect_env(tmp / f"prefect-{tag}"),
        # one data folder per backend: the two runs are mined at once under the same run name, and a shared
        # runs/<run>/clusters/<id>/ would be relinked by one while the other reads it
        "SHAPEMINER_DATA_DIR": str(tmp / f"data-{tag}"),
        "SHAPEMINER_DATABASE_URL": db,
        "SHAPEMINER_STORE_URL": store,
        "SHAPEMINER_BACKBONE": "silhouette",
    }


def _mine(world: Path, env: dict[str, str]) -> subprocess.Popen[str]:
    args = [sys.executable, "-m", "flows.cli", "mine", "--folder", str(world / "images"), "--masks",
            str(world / "masks"), "--name", RUN, "--min-size", "4", "--iters", "100"]  # fmt: skip
    e = {k: v for k, v in os.environ.items() if k not in ("SHAPEMINER_DEBUG", "PREFECT_API_URL")} | env
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e)


def _summary(proc: subprocess.Popen[str], what: str) -> dict[str, Any]:
    out, err = proc.communicate(timeout=400)
    assert proc.returncode == 0, f"mining into {what} failed:\n{err[-3000:]}"
    return dict(json.loads(out[out.index("{") : out.rindex("}") + 1]))


@pytest.fixture(scope="session")
def service_world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    world = tmp_path_factory.mktemp("service_world")
    generate_world(SynthConfig(shapes=3, views=8, size=64, seed=3), world)
    return world


@pytest.fixture(scope="session")
def service_pg_url() -> Iterator[str]:
    """A PostgreSQL database of the service tests alone, migrated, dropped at the end of the session."""
    from miner_core.catalogue.db import scratch_database

    with scratch_database(PG_ADMIN_URL, "shapeminer_svc", migrate=True) as url:
        yield url


_MINED: dict[str, Mined] = {}


def _mine_all(request: pytest.FixtureRequest, backends: list[str]) -> None:
    """Mine the world into every backend asked for that is not mined yet, concurrently."""
    missing = [b for b in backends if b not in _MINED]
    if not missing:
        return
    world: Path = request.getfixturevalue("service_world")
    tmp: Path = request.getfixturevalue("tmp_path_factory").mktemp("service_mined")
    store = f"file://{tmp}/store"
    procs = {}
    for b in missing:
        db = f"sqlite:///{tmp}/catalogue.db" if b == "sqlite" else request.getfixturevalue("service_pg_url")
        env = _env(tmp, db, store, b, request.getfixturevalue("prefect_env"))
        procs[b] = (_mine(world, env), db, env)
    for b, (proc, db, env) in procs.items():
        _MINED[b] = Mined(b, db, store, world, tmp, env, _summary(proc, b))


def _wanted(request: pytest.FixtureRequest) -> list[str]:
    """Both backends when the session will use PostgreSQL too (mined side by side), else SQLite alone."""
    marks = {m.name for item in request.session.items for m in item.iter_markers()}
    return (
        ["sqlite", "postgres"]
        if "postgres" in marks and request.config.getoption("-m") != "not postgres"
        else ["sqlite"]
    )


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def mined(request: pytest.FixtureRequest) -> Mined:
    """The mined catalogue on SQLite, then on PostgreSQL."""
    want = _wanted(request)
    if request.param not in want:
        want.append(request.param)
    _mine_all(request, want)
    return _MINED[request.param]


@pytest.fixture
def mined_sqlite(request: pytest.FixtureRequest) -> Mined:
    _mine_all(request, _wanted(request))
    return _MINED["sqlite"]


@pytest.fixture
def client(mined: Mined) -> Iterator[TestClient]:
    """A client of the app over the mined catalogue, writes enabled with :data:`TOKEN`."""
    from miner_core.service.app import create_app

    with TestClient(create_app(mined.settings(api_token=TOKEN)), raise_server_exceptions=False) as c:
        yield c
