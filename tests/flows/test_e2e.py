"""End to end in the production topology, all on loopback: a Prefect server, the catalogue on PostgreSQL,
meshes and images in S3, and the tasks on a dask.distributed cluster of separate worker processes, one of
which declares a GPU. A small world is mined; the catalogue is checked against the ground truth, every
object a row names is in S3, and every reconstruction ran on the GPU worker under the ``gpu`` tag. The
catalogue URL carries a password, which must be stored nowhere (catalogue, Prefect API, files)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import pytest
from sqlalchemy import func, select

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.models import Cluster, Image, Pose, Run, Shape
from miner_core.metrics.clustering import clustering_scores
from miner_core.store.s3 import S3Store
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.cli.runner import run
from tests.conftest import S3Endpoint, prefect_server

BIN = Path(sys.executable).parent


@pytest.fixture()
def own_prefect_server(tmp_path: Path, prefect_home: Callable[[Path], Path]) -> Iterator[str]:
    """A Prefect server of this test alone (it reads back every task run the server saw, and searches its
    database for the password), not the worker's shared one."""
    with prefect_server(prefect_home(tmp_path / "prefect-server"), tmp_path / "prefect-server.log") as url:
        yield url


@pytest.mark.e2e
@pytest.mark.slow
@pytest.mark.postgres
@pytest.mark.s3
def test_mine_on_postgres_s3_and_dask(
    tmp_path: Path, postgres_url: str, s3_endpoint: S3Endpoint, own_prefect_server: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    from distributed import Client, LocalCluster
    from sqlalchemy.engine import make_url

    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=3, views=8, size=64, seed=3), world)
    s3_endpoint.client().create_bucket(Bucket="e2e")
    # the catalogue URL carries a password (the server's trust auth ignores it): it must reach the workers
    # through their environment and be stored nowhere a catalogue reader or the Prefect API can see
    password = "pw-e2e-" + "7f3a9c1d5b"
    db_url = make_url(postgres_url).set(password=password).render_as_string(hide_password=False)
    env = {
        "PREFECT_API_URL": own_prefect_server,
        "PREFECT_HOME": str(tmp_path / "prefect-client"),
        "SHAPEMINER_DATA_DIR": str(tmp_path / "data"),
        "SHAPEMINER_DATABASE_URL": db_url,
        "SHAPEMINER_STORE_URL": "s3://e2e/mined",
        "SHAPEMINER_S3_ENDPOINT_URL": s3_endpoint.url,
        "SHAPEMINER_S3_REGION": "us-east-1",
        "SHAPEMINER_S3_ACCESS_KEY_ID": "test",
        "SHAPEMINER_S3_SECRET_ACCESS_KEY": "test",
        "SHAPEMINER_BACKBONE": "silhouette",
    }
    Path(env["PREFECT_HOME"]).mkdir()
    r = run("db", "upgrade", "--url", db_url, env=env)  # PostgreSQL is migrated by the operator, not the run
    assert r.returncode == 0, r.stderr
    for k, v in env.items():  # the workers inherit it: the secret never travels in task parameters
        monkeypatch.setenv(k, v)
    with LocalCluster(
        n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cl:
        gpu_log = (tmp_path / "gpu-worker.log").open("wb")
        gpu = subprocess.Popen([str(BIN / "dask"), "worker", cl.scheduler_address, "--nthreads", "1", "--name",
                                "gpu-worker", "--resources", "GPU=1", "--no-dashboard"],
                               stdout=gpu_log, stderr=subprocess.STDOUT)  # fmt: skip
        try:
            with Client(cl.scheduler_address) as client:
                client.wait_for_workers(2, timeout=120)
                gpu_addr = next(a for a, w in client.scheduler_info()["workers"].items() if w["name"] == "gpu-worker")
                client.get_task_stream()  # installs the scheduler's task-stream plugin before the run
                t0 = time.time()
                args = ["mine", "--folder", str(world / "images"), "--masks", str(world / "masks"), "--name", "e2e",
                        "--min-size", "4", "--iters", "60", "--dask", cl.scheduler_address]  # fmt: skip
                r = run(*args, env=env)
                assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
                stream = client.get_task_stream(start=t0)
        finally:
            gpu.terminate()
            gpu.wait(timeout=60)
            gpu_log.close()
    assert "reconstruction needs {'GPU': 1.0}" in r.stderr
    summary = json.loads(r.stdout[r.stdout.index("{") : r.stdout.rindex("}") + 1])
    assert summary["images"] == 24 and summary["clusters"] >= 2 and summary["shapes"] == summary["clusters"], summary

    # every reconstruction ran on the GPU worker; the other tasks could run anywhere
    recon = [t for t in stream if "reconstruct_task" in str(t["key"])]
    assert len(recon) == summary["clusters"] and {t["worker"] for t in recon} == {gpu_addr}, stream

    # the Prefect server saw the flow and its reconstruction tasks, tagged for the gpu concurrency limit
    runs = httpx.post(f"{own_prefect_server}/task_runs/filter", json={"task_runs": {"tags": {"all_": ["gpu"]}}}).json()
    assert len(runs) == summary["clusters"] and {t["state_type"] for t in runs} == {"COMPLETED"}

    # the catalogue against the ground truth, and every object a row names present in S3
    factory = open_catalogue(postgres_url)
    store = S3Store("s3://e2e/mined", s3_endpoint.url, "us-east-1", "test", "test")
    truth = {Path(im.file).name: im.instance for im in load_scene(world).truth.images}
    with factory() as s:  # the session's database is shared with other tests: look at this run only
        run_row = s.scalars(select(Run).where(Run.name == "e2e")).one()
        assert run_row.status == "succeeded" and run_row.counts["shapes"] == summary["shapes"]
        clusters = list(s.scalars(select(Cluster).where(Cluster.run_id == run_row.id)))
        label = {c.id: c.label for c in clusters}
        images = list(s.scalars(select(Image).where(Image.run_id == run_row.id)))
        assert len(images) == 24 and all(im.store_key and store.exists(im.store_key) for im in images)
        clustered = [im for im in images if im.cluster_id is not None]
        sc = clustering_scores(
            [truth[Path(im.source).name] for im in clustered], [label[im.cluster_id] for im in clustered]
        )
        assert sc.purity >= 0.6, sc
        shapes = list(s.scalars(select(Shape).where(Shape.cluster_id.in_(label))))
        assert len(shapes) == summary["shapes"]
        for sh in shapes:
            assert {"glb", "ply"} <= set(sh.mesh_keys) and sh.thumbnail_keys
            assert all(store.exists(k) for k in [*sh.mesh_keys.values(), *sh.thumbnail_keys])
        n_poses = s.scalar(select(func.count()).select_from(Pose).where(Pose.shape_id.in_([sh.id for sh in shapes])))
        assert n_poses == len(clustered)

    # no password in the run's record, in any Prefect flow or task run the API shows, or in any file of the run,
    # the worker logs, the Prefect client's results or the Prefect server's database (its logs included)
    with factory() as s:
        assert password not in json.dumps(s.scalars(select(Run).where(Run.name == "e2e")).one().settings)
    seen = [httpx.post(f"{own_prefect_server}/{kind}/filter", json={}).text for kind in ("flow_runs", "task_runs")]
    assert all(password not in text for text in seen) and "e2e" in seen[0]
    leaked = [p for p in tmp_path.rglob("*") if p.is_file() and password.encode() in p.read_bytes()]
    assert not leaked, leaked
