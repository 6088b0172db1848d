"""POST /api/runs: through a Prefect deployment over Prefect's REST API (a mock transport speaking that
API), and in the background as a real ``flows.cli mine`` process when no Prefect server is configured."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from miner_core.catalogue.db import open_catalogue
from miner_core.errors import UnknownNameError
from miner_core.service.launcher import LAUNCHERS, LaunchContext, PrefectLauncher, resolve_launcher
from miner_core.settings import Settings
from tests.service.conftest import TOKEN, Mined

AUTH = {"Authorization": f"Bearer {TOKEN}"}


def fake_prefect(
    seen: list[httpx.Request], deployments: dict[str, str], fail: int | None = None, active: int = 0
) -> httpx.MockTransport:
    """Prefect's REST API for deployments by name, flow-run creation and the count of flow runs (``active``
    whatever the filter)."""

    def handler(req: httpx.Request) -> httpx.Response:
        seen.append(req)
        path = req.url.path
        if fail:
            return httpx.Response(fail, json={"detail": "boom"})
        if req.method == "GET" and path.startswith("/api/deployments/name/"):
            name = path[len("/api/deployments/name/") :]
            if name in deployments:
                return httpx.Response(200, json={"id": deployments[name], "name": name.split("/")[1]})
            return httpx.Response(404, json={"detail": "Deployment not found"})
        if req.method == "POST" and path == "/api/flow_runs/count":
            return httpx.Response(200, json=active)
        if req.method == "POST" and path.endswith("/create_flow_run"):
            name = json.loads(req.content).get("name") or "clever-fox"  # Prefect's own name when none is given
            return httpx.Response(201, json={"id": "fr-123", "name": name, "state": {"type": "SCHEDULED"}})
        return httpx.Response(404)

    return httpx.MockTransport(handler)


def prefect_app(tmp_path: Path, transport: httpx.BaseTransport, **kw: object) -> TestClient:
    from miner_core.service.app import create_app

    (tmp_path / "data" / "photos").mkdir(parents=True, exist_ok=True)
    st = Settings(database_url=f"sqlite:///{tmp_path}/c.db", store_url=f"file://{tmp_path}/store", api_token=TOKEN,
                  data_dir=tmp_path / "data", run_roots=str(tmp_path / "data"), **kw)  # fmt: skip
    factory = open_catalogue(st.database_url)
    env = {"PREFECT_API_URL": "http://prefect.test:4200/api", "PREFECT_API_KEY": "pk-1"}
    launcher = resolve_launcher(LaunchContext(st, factory, env, transport))
    assert isinstance(launcher, PrefectLauncher)
    return TestClient(create_app(st, factory=factory, launcher=launcher), raise_server_exceptions=False)


def test_prefect_deployment_gets_a_flow_run(tmp_path: Path) -> None:
    seen: list[httpx.Request] = []
    deps = {"mine-folder/mine-folder": "dep-f", "mine-prompt/mine-prompt-chair": "dep-c"}
    c = prefect_app(tmp_path, fake_prefect(seen, deps))
    photos = tmp_path / "data" / "photos"
    body = {"folder": str(photos / ".." / "photos"), "name": "photos-1", "iters": 50}
    r = c.post("/api/runs", json=body, headers=AUTH)
    assert r.status_code == 202, r.text
    assert r.json() == {"name": "photos-1", "launcher": "prefect", "status": "scheduled", "flow_run_id": "fr-123",
                        "flow_run_name": "photos-1", "url": "/api/runs/photos-1"}  # fmt: skip
    get, post = seen[-2], seen[-1]
    assert get.url.path == "/api/deployments/name/mine-folder/mine-folder"
    assert post.url.path == "/api/deployments/dep-f/create_flow_run" and post.headers["authorization"] == "Bearer pk-1"
    assert json.loads(post.content)["name"] == "photos-1"  # the flow run is named after the run in Prefect too
    params = json.loads(post.content)["parameters"]
    assert params == {"path": str(photos.resolve()), "masks": None, "name": "photos-1", "min_size": 5, "iters": 50}
    r = c.post("/api/runs", json={"prompt": "Chair"}, headers=AUTH)
    assert r.status_code == 202 and seen[-2].url.path == "/api/deployments/name/mine-prompt/mine-prompt-chair"
    params = json.loads(seen[-1].content)["parameters"]
    today = datetime.now(UTC).strftime("%Y-%m-%d")
    assert params["prompt"] == "Chair" and params["name"] == f"chair-{today}" and params["num_images"] == 200
    r = c.post(
        "/api/runs", json={"prompt": "../../etc/passwd", "deployment": "mine-prompt/mine-prompt-chair"}, headers=AUTH
    )
    assert r.status_code == 202 and r.json()["name"] == f"etc-passwd-{today}"  # a default name is never a path
    r = c.post("/api/runs", json={"prompt": "godzilla"}, headers=AUTH)
    assert r.status_code == 422 and (
        "no Prefect deployment named 'mine-prompt/mine-prompt-godzilla' or 'mine-prompt/mine-prompt'"
        in r.json()["detail"]
    )
    # a prompt with no deployment of its own runs on the on-demand one, its parameters from the request
    deps["mine-prompt/mine-prompt"] = "dep-p"
    r = c.post("/api/runs", json={"prompt": "Desk lamp", "source": "openverse", "num_images": 40}, headers=AUTH)
    assert r.status_code == 202, r.text
    looked = [q.url.path for q in seen[-3:-1]]
    assert looked == ["/api/deployments/name/mine-prompt/mine-prompt-desk-lamp",
                      "/api/deployments/name/mine-prompt/mine-prompt"]  # fmt: skip
    assert seen[-1].url.path == "/api/deployments/dep-p/create_flow_run"
    params = json.loads(seen[-1].content)["parameters"]
    assert (params["prompt"], params["source"], params["num_images"]) == ("Desk lamp", "openverse", 40)
    r = c.post("/api/runs", json={"prompt": "Chair"}, headers=AUTH)  # its own deployment still wins
    assert r.status_code == 202 and seen[-1].url.path == "/api/deployments/dep-c/create_flow_run"


def test_queued_runs_whose_flow_run_ended_unstarted_are_failed_with_why(tmp_path: Path) -> None:
    """A queued run whose Prefect flow run is over although the run never started here (completed while
    filing into another catalogue, crashed before its flow began, deleted) is recorded failed, with the
    reason on GET /api/runs/{name}; one still waiting, and one that started, are left as they are."""
    from miner_core.catalogue.lifecycle import start_run

    states: dict[str, dict[str, str] | None] = {}
    created = iter(range(1, 100))

    def handler(req: httpx.Request) -> httpx.Response:
        if req.url.path.startswith("/api/deployments/name/"):
            return httpx.Response(200, json={"id": "dep-f", "name": "mine-folder"})
        if req.url.path.endswith("/create_flow_run"):
            fr = f"fr-{next(created)}"
            return httpx.Response(201, json={"id": fr, "name": json.loads(req.content)["name"]})
        if req.url.path == "/api/flow_runs/count":
            return httpx.Response(200, json=0)
        if req.url.path == "/api/flow_runs/filter":  # a flow run not given a state yet is scheduled
            ids = json.loads(req.content)["flow_runs"]["id"]["any_"]
            listed = {i: states.get(i, {"type": "SCHEDULED"}) for i in ids}
            return httpx.Response(200, json=[{"id": i, "name": f"run-{i}", "state": st} for i, st in listed.items()
                                             if st is not None])  # fmt: skip
        return httpx.Response(404)

    c = prefect_app(tmp_path, httpx.MockTransport(handler))
    for n in range(1, 6):
        r = c.post("/api/runs", json={"folder": str(tmp_path / "data" / "photos"), "name": f"r{n}"}, headers=AUTH)
        assert r.status_code == 202 and r.json()["flow_run_id"] == f"fr-{n}"
    states |= {"fr-1": {"type": "COMPLETED"}, "fr-2": {"type": "CRASHED", "message": "pull step: no such folder"},
               "fr-3": {"type": "PENDING"}, "fr-4": None, "fr-5": {"type": "COMPLETED"}}  # fmt: skip
    ctx = c.app.state.ctx  # type: ignore[attr-defined]
    start_run(ctx.factory, "r5", "folder")  # its flow began (and files here): not this reconciliation's
    runs = {n: c.get(f"/api/runs/r{n}").json() for n in range(1, 6)}  # the first read's sweep reconciles
    assert {n: r["status"] for n, r in runs.items()} == {1: "failed", 2: "failed", 3: "queued", 4: "failed",
                                                         5: "running"}  # fmt: skip
    assert "completed without starting the run in this catalogue" in runs[1]["failure"]["reason"]
    assert "SHAPEMINER_DATABASE_URL" in runs[1]["failure"]["reason"]
    crashed = "its Prefect flow run run-fr-2 ended CRASHED before the run started: pull step: no such folder"
    assert runs[2]["failure"]["reason"] == crashed
    assert "fr-4 no longer exists" in runs[4]["failure"]["reason"]
    assert ctx.launcher.reconcile() == []  # nothing queued is over now; r3 waits on


def test_reconciliation_without_prefect_leaves_the_runs_readable(tmp_path: Path) -> None:
    """Prefect away: the sweep's reconciliation fails quietly, the run stays queued and readable."""
    from miner_core.catalogue.lifecycle import queue_run
    from miner_core.service.launcher import LaunchError

    def down(req: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=req)

    c = prefect_app(tmp_path, httpx.MockTransport(down))
    ctx = c.app.state.ctx  # type: ignore[attr-defined]
    queue_run(ctx.factory, "waiting", "folder", flow_run_id="fr-9")
    with pytest.raises(LaunchError, match="Prefect API unreachable"):
        ctx.launcher.reconcile()
    r = c.get("/api/runs/waiting")
    assert r.status_code == 200 and r.json()["status"] == "queued"


def test_prefect_down_or_refusing_is_503(tmp_path: Path) -> None:
    def down(req: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=req)

    for transport in (httpx.MockTransport(down), fake_prefect([], {}, fail=500)):
        r = prefect_app(tmp_path, transport).post("/api/runs", json={"prompt": "chair"}, headers=AUTH)
        assert r.status_code == 503 and "Prefect API" in r.json()["detail"] and "prefect.test" not in r.text


def test_a_busy_prefect_is_asked_again(tmp_path: Path) -> None:
    """Prefect's 503 while its database is locked (SQLite, its scheduler writing) is retried as its own client
    retries it: the run is created on the third try, after waits of 0.25 and 0.5 s; a Prefect that stays busy
    gets four tries, then the API answers 503 within the policy's seconds."""
    from miner_core.acquire.retry import Clock

    inner = fake_prefect([], {"mine-prompt/mine-prompt-chair": "dep-c"})
    busy = {"left": 2}

    def flaky(req: httpx.Request) -> httpx.Response:
        if req.url.path.endswith("/create_flow_run") and busy["left"] > 0:
            busy["left"] -= 1
            return httpx.Response(503, json={"detail": "Service Unavailable"})
        return inner.handle_request(req)

    seen: list[httpx.Request] = []
    for left, status, tries in ((2, 202, 3), (99, 503, 4)):
        busy["left"], slept = left, []
        seen.clear()
        c = prefect_app(tmp_path / str(left), httpx.MockTransport(lambda r: (seen.append(r), flaky(r))[1]))
        c.app.state.ctx.launcher.clock = Clock(sleep=slept.append)  # type: ignore[attr-defined]
        r = c.post("/api/runs", json={"prompt": "chair"}, headers=AUTH)
        assert r.status_code == status, r.text
        assert sum(q.url.path.endswith("/create_flow_run") for q in seen) == tries
        assert slept == [0.25, 0.5, 1.0][: tries - 1]
    # the reconciliation, inside a read of the runs, asks once: the next sweep asks again
    from miner_core.catalogue.lifecycle import queue_run
    from miner_core.service.launcher import LaunchError

    c = prefect_app(tmp_path / "reads", fake_prefect([], {}, fail=503))
    ctx, slept = c.app.state.ctx, []  # type: ignore[attr-defined]
    ctx.launcher.clock = Clock(sleep=slept.append)
    queue_run(ctx.factory, "waiting", "folder", flow_run_id="fr-9")
    with pytest.raises(LaunchError, match="503"):
        ctx.launcher.reconcile()
    assert slept == [] and c.get("/api/runs/waiting").json()["status"] == "queued"


def test_launchers_by_name() -> None:
    assert LAUNCHERS.names() == ["prefect", "subprocess"]
    with pytest.raises(UnknownNameError, match="valid names: prefect, subprocess"):
        LAUNCHERS.get("celery")


@pytest.mark.slow
def test_background_run_without_prefect_server(
    mined_sqlite: Mined, tmp_path: Path, prefect_home: Callable[[Path], Path]
) -> None:
    """A real ``flows.cli mine`` in the background: 202 at once, the run row ``queued`` (then running), then
    ``succeeded`` with its shapes listed; a run that fails is marked ``failed``."""
    from miner_core.service.app import create_app

    w = mined_sqlite.world
    st = Settings(database_url=f"sqlite:///{tmp_path}/c.db", store_url=f"file://{tmp_path}/store", api_token=TOKEN,
                  data_dir=tmp_path / "data", run_launcher="subprocess", backbone="silhouette",
                  run_roots=f"{w},{tmp_path}")  # fmt: skip
    # no Prefect server: each run brings the ephemeral one (its database migrated, as after a first run)
    env = {"PREFECT_HOME": str(prefect_home(tmp_path / "prefect"))}
    app = create_app(st, environ={**__import__("os").environ, **env, "SHAPEMINER_BACKBONE": "silhouette"})
    c = TestClient(app, raise_server_exceptions=False)
    body = {"folder": str(w / "images"), "masks": str(w / "masks"), "name": "api-run", "min_size": 4, "iters": 30}
    r = c.post("/api/runs", json=body, headers=AUTH)
    assert r.status_code == 202, r.text
    assert r.json()["launcher"] == "subprocess" and r.json()["name"] == "api-run"
    assert c.get("/api/runs/api-run").json()["status"] in ("queued", "running")  # queued until its flow starts
    assert c.post("/api/runs", json=body, headers=AUTH).status_code == 409  # still running
    empty = tmp_path / "empty"
    empty.mkdir()
    r = c.post("/api/runs", json={"folder": str(empty), "name": "doomed"}, headers=AUTH)
    assert r.status_code == 202
    launcher = app.state.ctx.launcher
    assert launcher.wait("api-run", 300) == 0
    assert launcher.wait("doomed", 300) != 0
    for _ in range(50):  # the watcher thread marks the failure
        if c.get("/api/runs/doomed").json()["status"] == "failed":
            break
        time.sleep(0.1)
    doomed = c.get("/api/runs/doomed").json()
    assert doomed["status"] == "failed" and doomed["failure"]["reason"], doomed  # with why, not just failed
    d = c.get("/api/runs/api-run").json()
    assert d["status"] == "succeeded" and d["counts"]["images"] == 24 and d["attempts"] == 1
    assert [st["stage"] for st in d["stages"]] == ["masks", "group", "reconstruct", "file"]
    assert next(st for st in d["stages"] if st["stage"] == "reconstruct")["done"] == d["counts"]["shapes"]
    listed = c.get("/api/shapes", params={"run": "api-run"}).json()
    assert listed["total"] == d["counts"]["shapes"] >= 1
    log = (tmp_path / "data" / "runs" / "api-run" / "launch.log").read_text()
    assert TOKEN not in log
