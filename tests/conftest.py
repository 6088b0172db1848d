"""Shared fixtures: small synthetic worlds written once per session."""

from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from miner_core.synthetic.families import FAMILIES
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world

# The rigid-group merge (SHAPEMINER_MERGE_REGISTERED, on by default) matches every pair of a folder's images
# with SIFT: 5-8 s for each 36-image world the suite mines, where the renders never form a group. It is off
# for the suite's mining runs (and their subprocesses) and tested where it matters: tests/features/
# test_rigid_groups.py (the rule, exact tracks, the real photographs) and test_features_cli.py (the grouping
# with it on, through the CLI and its settings).
os.environ.setdefault("SHAPEMINER_MERGE_REGISTERED", "false")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """The files that hold a ``slow`` test (each a few minutes of real mining runs) first, in their order, so
    that xdist's workers (``--dist loadfile --no-loadscope-reorder``, as ``make test`` runs) start them at
    once and the many short files fill the gaps; by default xdist hands out the files with the fewest tests
    last, and the one-test resume file alone made the last four minutes of the run."""
    slow = {item.path for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.path not in slow)  # stable: each file's own order is kept


SHARED_SCOPES = ("tests/service/",)
"""Folders whose files xdist hands to one worker, as one unit: the service tests share one mined catalogue per
worker (tests/service/conftest.py, about two minutes of mining on these two cores), mined once, not once
on each worker."""


def pytest_xdist_make_scheduler(config: pytest.Config, log: Any) -> Any:
    """Under ``--dist loadfile``, each of :data:`SHARED_SCOPES` is one unit of work; otherwise xdist's own."""
    if config.getoption("dist") != "loadfile":
        return None
    from xdist.scheduler import LoadFileScheduling

    class Scheduling(LoadFileScheduling):  # type: ignore[misc]
        def _split_scope(self, nodeid: str) -> str:
            return next((s for s in SHARED_SCOPES if nodeid.startswith(s)), None) or super()._split_scope(nodeid)

    return Scheduling(config, log)


@pytest.fixture(scope="session")
def world_all_families(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    """Every family once, 3 views each, 96 px, seed 5."""
    out = tmp_path_factory.mktemp("world_all")
    generate_world(SynthConfig(shapes=len(FAMILIES), views=3, size=96, seed=5), out)
    return load_scene(out)


@pytest.fixture(scope="session")
def world_oracle(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    """Three instances with 8 views each at 96 px: enough views for a meaningful visual hull."""
    out = tmp_path_factory.mktemp("world_oracle")
    generate_world(SynthConfig(shapes=3, views=8, size=96, seed=2, families=["chair", "table", "stool"]), out)
    return load_scene(out)


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file below ``root`` by relative path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


PG_ADMIN_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """A fresh PostgreSQL database on the local server (trust auth), dropped at the end of the session."""
    from miner_core.catalogue.db import scratch_database

    with scratch_database(PG_ADMIN_URL, "shapeminer_test") as url:
        yield url


@dataclass
class S3Endpoint:
    """A moto S3 server on loopback and the environment a client needs to reach it."""

    url: str
    server: Any

    def client(self) -> Any:
        import boto3

        return boto3.client(
            "s3", endpoint_url=self.url, region_name="us-east-1", aws_access_key_id="test", aws_secret_access_key="test"
        )


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[S3Endpoint]:
    """A real S3 endpoint over HTTP on 127.0.0.1 (moto's server mode), stopped at the end of the session."""
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield S3Endpoint(f"http://{host}:{port}", server)
    finally:
        server.stop()


@pytest.fixture(scope="session")
def prefect_home(tmp_path_factory: pytest.TempPathFactory, worker_id: str) -> Callable[[Path], Path]:
    """Make a ``PREFECT_HOME`` whose Prefect database is already migrated, as on any machine after its first
    run. A new database costs Prefect's ephemeral server (and ``prefect server start``) about 13 s of
    migrations at its first start, 20 s in all; with the migrated copy it starts in about 7 s. The copy is
    migrated once per test session, under a lock that the xdist workers share."""
    root = tmp_path_factory.getbasetemp()
    root = root.parent if worker_id != "master" else root  # the folder every worker's base folder is in
    template = root / "prefect-template" / "prefect.db"
    with (root / "prefect-template.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not template.exists():
            work = root / "prefect-template.partial"
            shutil.rmtree(work, ignore_errors=True)
            work.mkdir()
            env = {**os.environ, "PREFECT_HOME": str(work)}
            env.pop("PREFECT_API_URL", None)
            r = subprocess.run([PREFECT, "server", "database", "upgrade", "-y"], env=env, capture_output=True,
                               text=True, timeout=300)  # fmt: skip
            assert r.returncode == 0 and (work / "prefect.db").is_file(), r.stdout[-2000:] + r.stderr[-2000:]
            work.rename(template.parent)

    def make(home: Path) -> Path:
        home.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, home / "prefect.db")
        return home

    return make


PREFECT = str(Path(sys.executable).with_name("prefect"))  # the venv's Prefect command line


def prefect_cli(*args: str, env: dict[str, str], cwd: Path | None = None, timeout: float = 180) -> str:
    """``prefect --no-prompt <args>`` under ``env`` (its ``PREFECT_HOME`` or ``PREFECT_API_URL``); it must
    succeed; its stdout."""
    r = subprocess.run([PREFECT, "--no-prompt", *args], env=env, cwd=cwd, capture_output=True, text=True,
                       timeout=timeout)  # fmt: skip
    assert r.returncode == 0, f"prefect {' '.join(args)}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    return r.stdout


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def prefect_server(home: Path, log: Path) -> Iterator[str]:
    """``prefect server start`` on a free loopback port (its SQLite database under ``home``; the UI and the
    telemetry off), yielding its API URL once ``/health`` answers; stopped on exit."""
    import httpx

    port = free_port()
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
           "PREFECT_SERVER_UI_ENABLED": "false"}  # fmt: skip
    env.pop("PREFECT_API_URL", None)
    with log.open("wb") as out:
        p = subprocess.Popen([PREFECT, "server", "start", "--host", "127.0.0.1", "--port", str(port)], env=env,
                             stdout=out, stderr=subprocess.STDOUT)  # fmt: skip
        url = f"http://127.0.0.1:{port}/api"
        try:
            deadline = time.monotonic() + 120
            while True:
                assert p.poll() is None, log.read_text()
                try:
                    if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                        break
                except httpx.HTTPError:
                    pass
                assert time.monotonic() < deadline, "prefect server did not start:\n" + log.read_text()
                time.sleep(0.5)
            yield url
        finally:
            p.terminate()
            p.wait(timeout=30)


@pytest.fixture(scope="session")
def prefect_api(tmp_path_factory: pytest.TempPathFactory, prefect_home: Callable[[Path], Path]) -> Iterator[str]:
    """One Prefect server for this worker's mining runs, as a deployment's runs have one. Without it each
    ``shapeminer mine`` starts Prefect's ephemeral server (the command imports it, 7 s on these 2 cores, and
    waits 12-14 s for it to come up): about 14 s of each run (a 12-image world: 47 s a run, 32-35 s against a
    running server). tests/flows/test_resume.py keeps the ephemeral server (its crash takes the server down
    with the run, as a user's ``kill -9`` does), tests/service/test_launcher.py's background run too (the
    service on a machine without a Prefect server), and tests/flows/test_e2e.py has a server of its own (it
    reads every task run the server saw)."""
    base = tmp_path_factory.mktemp("prefect-api")
    with prefect_server(prefect_home(base / "home"), base / "server.log") as url:
        yield url


@pytest.fixture(scope="session")
def prefect_env(prefect_api: str) -> Callable[[Path], dict[str, str]]:
    """The Prefect part of a mining run's environment: the worker's server (:func:`prefect_api`) and a
    ``PREFECT_HOME`` of the run's own, created, where Prefect keeps the run's results and cache records
    (a rerun with the same home resumes from them; no other test sees them)."""

    def make(home: Path) -> dict[str, str]:
        home.mkdir(parents=True, exist_ok=True)
        return {"PREFECT_HOME": str(home), "PREFECT_API_URL": prefect_api}

    return make


@contextlib.contextmanager
def image_host(folder: Path) -> Iterator[str]:
    """``folder``'s files served over HTTP on 127.0.0.1 (an image host the download guard must be told
    about: ``SHAPEMINER_DOWNLOAD_ALLOW_HOSTS``); yields its base URL."""
    import functools
    from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
    from threading import Thread

    class Quiet(SimpleHTTPRequestHandler):
        def log_message(self, *args: object) -> None:
            pass

    server = ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(folder)))
    Thread(target=server.serve_forever, daemon=True).start()
    try:
        yield f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def caption_index(dest: Path, base: str, files: list[str], caption: str, others: int = 0) -> Path:
    """A caption index in the img2dataset input layout (``dest/part-00000.parquet``: url, caption, LICENSE):
    each of ``files`` under ``base`` captioned ``"<caption>, photo <k>"`` (CC BY 4.0), then ``others`` rows of
    missing images captioned as red cars (no licence). Returns ``dest``."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rows = [{"url": f"{base}/{f}", "caption": f"{caption}, photo {k}", "LICENSE": "CC BY 4.0"}
            for k, f in enumerate(files)]  # fmt: skip
    rows += [{"url": f"{base}/missing-{k}.png", "caption": f"a red car on a road {k}", "LICENSE": None}
             for k in range(others)]  # fmt: skip
    dest.mkdir(parents=True)
    pq.write_table(pa.Table.from_pylist(rows), dest / "part-00000.parquet")
    return dest
