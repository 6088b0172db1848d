"""The shipped deployments on a real Prefect server: ``deploy/prefect.yaml`` deployed as its header says, its
schedules as Prefect plans them, and runs asked of the service (``POST /api/runs``, the ``prefect``
launcher) mined by process workers into the service's own catalogue: a folder by a worker of the ``cpu``
pool, and a prompt by one of the ``gpu`` pool (the prompt deployments' pool, scheduled ones included),
which acquires the prompt's images from the caption index it is given (a loopback image host).

The worker runs in another working directory than the service (as on a machine of its own; the deployment's
pull step moves each flow run to the checkout), and both are given the data folder alone, as a user of the
embedded defaults gives it: the run the service queued must be the run the worker files.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import shlex
import subprocess
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.testclient import TestClient

from miner_core.settings import Settings
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.conftest import PREFECT, caption_index, image_host, prefect_cli, prefect_server
from tests.service.conftest import TOKEN

ROOT = Path(__file__).resolve().parents[2]
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _api(method: str, url: str, **kwargs: Any) -> httpx.Response:
    """A request to the Prefect API, retried as Prefect's own client retries it: the server answers 503 while
    its SQLite database is locked (its scheduler loop writing the runs a deploy planned, under load)."""
    for _ in range(20):
        r = httpx.request(method, url, timeout=30, **kwargs)
        if r.status_code != 503:
            break
        time.sleep(0.5)
    r.raise_for_status()
    return r


@pytest.fixture()
def deployed(tmp_path: Path, prefect_home: Callable[[Path], Path]) -> Iterator[tuple[str, dict[str, str]]]:
    """A Prefect server set up by the commands of ``deploy/prefect.yaml``'s header (the work pools, the ``gpu``
    tag's limit) with every deployment of the file (its pull step pointed at this checkout instead of the
    image's ``/opt/shapeminer``): its API URL and the environment of a client of it, without any catalogue,
    store or data folder of the test process."""
    with prefect_server(prefect_home(tmp_path / "prefect-server"), tmp_path / "server.log") as api:
        own = ("SHAPEMINER_DATABASE_URL", "SHAPEMINER_STORE_URL", "SHAPEMINER_DATA_DIR", "SHAPEMINER_DEBUG")
        env = {k: v for k, v in os.environ.items() if k not in own}
        env |= {"PREFECT_API_URL": api, "PREFECT_HOME": str(tmp_path / "prefect-client")}
        shipped = (ROOT / "deploy" / "prefect.yaml").read_text()
        setup = [m.group(1) for m in re.finditer(r"^#[ \t]+prefect (.+?)(?:[ \t]+#.*)?$", shipped, flags=re.M)]
        assert len(setup) == 3, setup  # the header's commands, run as written: the pools and the gpu limit
        procs = [subprocess.Popen([PREFECT, "--no-prompt", *shlex.split(c)], env=env, cwd=ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.STDOUT, text=True) for c in setup]  # fmt: skip
        for command, p in zip(setup, procs, strict=True):  # at once: each is a Prefect CLI start of seconds
            out, _ = p.communicate(timeout=180)
            assert p.returncode == 0, f"prefect {command}:\n{out[-3000:]}"
        assert "directory: /opt/shapeminer\n" in shipped
        (tmp_path / "prefect.yaml").write_text(shipped.replace("directory: /opt/shapeminer\n", f"directory: {ROOT}\n"))
        prefect_cli("deploy", "--all", "--prefect-file", str(tmp_path / "prefect.yaml"), env=env, cwd=ROOT)
        yield api, env


def _stop(worker: subprocess.Popen[bytes]) -> None:
    """Stop a Prefect worker: SIGTERM, then SIGKILL when it has not exited within 20 s (a worker shutting
    down once took more than a minute beside the rest of the suite, and lived on past its server)."""
    worker.terminate()
    try:
        worker.wait(timeout=20)
    except subprocess.TimeoutExpired:
        worker.kill()
        worker.wait(timeout=30)


@contextlib.contextmanager
def _worker(
    pool: str, env: dict[str, str], cwd: Path, log: Path
) -> Iterator[Callable[[TestClient, str], dict[str, Any]]]:
    """A Prefect worker of ``pool`` (one flow run at a time) in ``cwd``, stopped on exit; yields ``ended(client,
    name)``, which waits up to 7 minutes for the run ``name`` to end in the service's catalogue and returns it
    as ``GET /api/runs/{name}`` shows it, asserting that it succeeded (the worker's log's tail otherwise)."""
    with log.open("wb") as out:
        worker = subprocess.Popen([PREFECT, "worker", "start", "--pool", pool, "--limit", "1"], env=env, cwd=cwd,
                                  stdout=out, stderr=subprocess.STDOUT)  # fmt: skip

    def ended(c: TestClient, name: str) -> dict[str, Any]:
        deadline = time.monotonic() + 420
        while (run := c.get(f"/api/runs/{name}").json()).get("status") not in ("succeeded", "failed", "crashed"):
            assert worker.poll() is None, log.read_text()[-3000:]
            assert time.monotonic() < deadline, (run, log.read_text()[-3000:])
            time.sleep(0.5)
        assert run["status"] == "succeeded", (run, log.read_text()[-3000:])
        return dict(run)

    try:
        yield ended
    finally:
        _stop(worker)


def _flow_runs(api: str, **filters: Any) -> list[dict[str, Any]]:
    r = _api("POST", f"{api}/flow_runs/filter", json={"flow_runs": filters, "sort": "EXPECTED_START_TIME_ASC"})
    return list(r.json())


def _deployment(api: str, name: str) -> dict[str, Any]:
    r = _api("GET", f"{api}/deployments/name/{name}")
    return dict(r.json())


def _check_schedules(api: str) -> None:
    """The schedules as Prefect plans them: every night at 02:00 UTC for chairs, Sundays at 04:00 for
    Godzilla, on the ``gpu`` pool, with the file's parameters."""
    for name, hour, days in (("mine-prompt/mine-prompt-chair", 2, range(7)), ("mine-prompt/mine-prompt-godzilla", 4,
                                                                               [6])):  # fmt: skip
        dep = _deployment(api, name)
        # Prefect's scheduler fills the next runs in within seconds of a deploy (a loop of its own, later
        # under load); asked now, it plans the same runs from the same schedule, once
        _api("POST", f"{api}/deployments/{dep['id']}/schedule", json={"min_runs": 3})
        planned = _flow_runs(api, deployment_id={"any_": [dep["id"]]}, state={"type": {"any_": ["SCHEDULED"]}})
        starts = [datetime.fromisoformat(r["expected_start_time"]) for r in planned]
        assert len(starts) >= 2 and all(s.utcoffset() == timedelta(0) for s in starts), (name, starts)
        assert all((s.hour, s.minute, s.weekday() in days) == (hour, 0, True) for s in starts), (name, starts)
        gaps = {(b - a).days for a, b in itertools.pairwise(starts)}
        assert gaps == ({1} if len(days) == 7 else {7}), (name, starts)
        assert planned[0]["work_queue_name"] == "default" and dep["work_pool_name"] == "gpu"
        assert planned[0]["parameters"]["prompt"] in ("chair", "godzilla figure")


@pytest.mark.slow
def test_schedules_and_deployed_runs_filed_where_the_service_queued_them(
    tmp_path: Path, deployed: tuple[str, dict[str, str]]
) -> None:
    from miner_core.service.app import create_app

    api, env = deployed
    _check_schedules(api)
    gpu = _api("GET", f"{api}/concurrency_limits/tag/gpu")
    assert gpu.status_code == 200 and gpu.json()["concurrency_limit"] == 1  # one reconstruction per GPU
    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=2, views=8, size=64, seed=3), world)
    data = tmp_path / "data"  # the one data folder the service and the worker are given, and nothing else
    st = Settings(data_dir=data, api_token=TOKEN, run_launcher="prefect", run_roots=str(world),
                  prompt_source="captions")  # fmt: skip
    assert st.database_url == f"sqlite:///{data}/catalogue.db"
    c = TestClient(create_app(st, environ=env), raise_server_exceptions=False)
    body = {"folder": str(world / "images"), "masks": str(world / "masks"), "min_size": 4, "iters": 30}
    # a run an operator cancels in Prefect before any worker takes it: failed in the catalogue, with why
    r = c.post("/api/runs", json=body | {"name": "cancelled-1"}, headers=AUTH)
    assert r.status_code == 202, r.text
    cancel = {"state": {"type": "CANCELLED", "message": "cancelled by an operator"}, "force": True}
    _api("POST", f"{api}/flow_runs/{r.json()['flow_run_id']}/set_state", json=cancel)
    worker_env = env | {"SHAPEMINER_DATA_DIR": str(data), "SHAPEMINER_BACKBONE": "silhouette",
                        "PREFECT_HOME": str(tmp_path / "prefect-worker"),
                        "PREFECT_WORKER_QUERY_SECONDS": "1"}  # polls every second, not every 10  # fmt: skip
    elsewhere = tmp_path / "worker-cwd"
    elsewhere.mkdir()
    with _worker("cpu", worker_env, elsewhere, tmp_path / "worker.log") as ended:
        r = c.post("/api/runs", json=body | {"name": "nightly-1"}, headers=AUTH)
        assert r.status_code == 202, r.text
        assert r.json()["launcher"] == "prefect" and r.json()["flow_run_name"] == "nightly-1"
        flow_run_id = r.json()["flow_run_id"]
        run = ended(c, "nightly-1")
    assert run["flow_run_id"] == flow_run_id and run["counts"]["images"] == 16
    assert [s["stage"] for s in run["stages"]] == ["masks", "group", "reconstruct", "file"]
    listed = c.get("/api/shapes", params={"run": "nightly-1"}).json()
    assert run["counts"]["shapes"] >= 1 and listed["total"] == run["counts"]["shapes"]
    fr = _api("GET", f"{api}/flow_runs/{flow_run_id}").json()
    assert fr["state"]["type"] == "COMPLETED" and fr["name"] == "nightly-1"  # named after the run in Prefect too
    assert fr["parameters"]["path"] == str((world / "images").resolve()) and (data / "runs" / "nightly-1").is_dir()
    # a prompt with no deployment of its own goes to the on-demand one, on the gpu pool, which no worker serves yet
    prompt = {"prompt": "Desk lamp", "source": "captions", "num_images": 16, "min_size": 4, "iters": 30}
    r = c.post("/api/runs", json=prompt, headers=AUTH)
    assert r.status_code == 202, r.text
    lamps = r.json()["name"]
    fr = _api("GET", f"{api}/flow_runs/{r.json()['flow_run_id']}").json()
    assert fr["deployment_id"] == _deployment(api, "mine-prompt/mine-prompt")["id"] and fr["work_queue_name"]
    assert fr["name"] == lamps == f"desk-lamp-{datetime.now(UTC):%Y-%m-%d}"
    assert fr["parameters"]["source"] == "captions" and fr["state"]["type"] == "SCHEDULED"
    # a gpu worker takes it and mines the prompt from the caption index it is given, as a scheduled run is mined
    with image_host(world / "images") as host:
        files = sorted(p.name for p in (world / "images").iterdir())
        gpu_env = worker_env | {"SHAPEMINER_CAPTION_INDEX": str(caption_index(tmp_path / "captions", host, files,
                                                                              "a desk lamp")),
                                "SHAPEMINER_DOWNLOAD_ALLOW_HOSTS": host.removeprefix("http://")}  # fmt: skip
        with _worker("gpu", gpu_env, elsewhere, tmp_path / "gpu-worker.log") as ended:
            run = ended(c, lamps)
    assert run["source_kind"] == "prompt" and run["prompt"] == "Desk lamp" and run["counts"]["images"] == 16, run
    assert run["acquisition"]["captions"]["ok"] == 16 and run["counts"]["shapes"] >= 1, run
    shapes = c.get("/api/shapes", params={"run": lamps}).json()["items"]
    assert len(shapes) == run["counts"]["shapes"]
    detail = c.get(f"/api/shapes/{shapes[0]['id']}").json()
    assert detail["images"] and all(im["file"].startswith(f"{host}/") for im in detail["images"]), detail["images"]
    assert all("desk lamp" in im["caption"] and im["licence"] == "CC BY 4.0" for im in detail["images"])
    assert _api("GET", f"{api}/flow_runs/{fr['id']}").json()["state"]["type"] == "COMPLETED"
    cancelled = c.get("/api/runs/cancelled-1").json()
    assert cancelled["status"] == "failed", cancelled
    assert cancelled["failure"]["reason"] == (
        "its Prefect flow run cancelled-1 ended CANCELLED before the run started: cancelled by an operator"
    )


def test_flow_runs_are_named_after_their_run() -> None:
    """A scheduled run (no ``name``) reads ``<prompt slug>-<UTC date>`` in Prefect, as the run it files; a
    folder run started without a name (from the Prefect UI) is named after its folder."""
    from flows.mining import flow_run_name, mine_folder, mine_prompt, run_name_of

    today = datetime.now(UTC).strftime("%Y-%m-%d")
    assert run_name_of({"prompt": "Godzilla figure", "num_images": 300}) == f"godzilla-figure-{today}"
    assert run_name_of({"prompt": "chair", "name": "chairs-a"}) == "chairs-a"
    assert run_name_of({"path": "/data/Office Chairs/"}) == "office-chairs"  # as shapeminer mine names it
    assert run_name_of({"path": "/"}) == "folder-run"
    assert mine_folder.flow_run_name is flow_run_name and mine_prompt.flow_run_name is flow_run_name
