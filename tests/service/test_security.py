"""Security and resource limits of the service, each against the real app (TestClient), a real catalogue
(SQLite, and PostgreSQL where SQL differs) and the real launchers: folder runs confined to the run roots,
the cap on runs in progress, start-up refusal of placeholder tokens, failure reasons that do not map the
miner's network, byte-bounded caches, SQL-aggregated statistics, paged run listings, bounded metric
labels, whole-key checks and the child's environment."""

from __future__ import annotations

import hashlib
import io
import itertools
import json
import math
import os
import subprocess
import sys
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
import trimesh
from fastapi.testclient import TestClient
from sqlalchemy import event, select
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue import queries
from miner_core.catalogue.db import open_catalogue, scratch_database
from miner_core.catalogue.models import Cluster, Image, Run, Shape
from miner_core.errors import ConfigError
from miner_core.service.context import LRU, OVERLAY_CACHE_BYTES, ServiceContext
from miner_core.service.launcher import (
    LaunchContext,
    LaunchResult,
    PrefectLauncher,
    RunRequest,
    SubprocessLauncher,
    resolve_launcher,
)
from miner_core.settings import Settings
from miner_core.store.schemes import open_store
from tests.conftest import PG_ADMIN_URL
from tests.service.conftest import TOKEN, Mined
from tests.service.test_launcher import fake_prefect

AUTH = {"Authorization": f"Bearer {TOKEN}"}


class RecordingLauncher:
    """Records what it is asked to start; ``active`` runs are in progress, each launch one more unless not
    ``counting`` (then the API's cap is never reached)."""

    name = "recorder"

    def __init__(self, active: int = 0, counting: bool = True) -> None:
        self.requests: list[RunRequest] = []
        self.active = active
        self.counting = counting
        self.reconciled = 0

    def launch(self, req: RunRequest) -> LaunchResult:
        self.requests.append(req)
        self.active += self.counting
        return LaunchResult(req.name, self.name)

    def in_progress(self) -> int:
        return self.active

    def reconcile(self) -> list[str]:
        self.reconciled += 1
        return []


def settings(tmp_path: Path, **kw: Any) -> Settings:
    base: dict[str, Any] = {"database_url": f"sqlite:///{tmp_path}/c.db", "store_url": f"file://{tmp_path}/store",
                            "data_dir": tmp_path / "data", "api_token": TOKEN,
                            "run_launcher": "subprocess"}  # fmt: skip
    return Settings(**{**base, **kw})


def app_client(st: Settings, **kw: Any) -> TestClient:
    from miner_core.service.app import create_app

    return TestClient(create_app(st, **kw), raise_server_exceptions=False)


# ---------------------------------------------------------------------------------------------- run roots


@pytest.fixture
def roots(tmp_path: Path) -> dict[str, Path]:
    """Two run roots (the second configured through a symlink), folders inside, and things outside."""
    a, b_real, outside = tmp_path / "roots" / "a", tmp_path / "roots" / "b-real", tmp_path / "outside"
    for d in (a / "photos" / "sub", a / "masks", b_real / "set", outside / "secret"):
        d.mkdir(parents=True)
    (tmp_path / "roots" / "b").symlink_to(b_real, target_is_directory=True)
    (a / "escape").symlink_to(outside / "secret", target_is_directory=True)  # inside a root, pointing out
    (a / "alias").symlink_to(a / "photos", target_is_directory=True)  # inside, pointing inside
    (a / "file.jpg").write_bytes(b"x")
    return {"a": a, "b": tmp_path / "roots" / "b", "b_real": b_real, "outside": outside}


def post_folder(c: TestClient, folder: str, masks: str | None = None, name: str = "f") -> httpx.Response:
    body: dict[str, Any] = {"folder": folder, "name": name, **({"masks": masks} if masks is not None else {})}
    return c.post("/api/runs", json=body, headers=AUTH)


def test_folder_runs_are_confined_to_the_run_roots(tmp_path: Path, roots: dict[str, Path]) -> None:
    rec = RecordingLauncher()
    st = settings(tmp_path, run_roots=f"{roots['a']}, {roots['b']}", api_max_runs=100)
    c = app_client(st, launcher=rec)
    a = roots["a"]
    refused = [
        "/",
        "/root",
        "/etc/passwd",
        "/nonexistent/folder",  # the same answer whether the path exists or not
        str(a / "escape"),  # a symlink inside a root pointing outside
        str(a / "escape" / ".."),
        str(a / ".." / ".." / "outside" / "secret"),  # climbing out with ..
        str(a / "photos" / ".." / ".." / "a-sibling"),
        str(roots["outside"]),
        str(tmp_path / "roots"),  # the roots' parent
        "photos",  # relative: never resolved against the service's working folder
        "../../etc",
    ]
    details = set()
    for folder in refused:
        r = post_folder(c, folder)
        assert r.status_code == 403, (folder, r.status_code, r.text)
        detail = r.json()["detail"]
        assert "SHAPEMINER_RUN_ROOTS" in detail and str(tmp_path) not in r.text, (folder, detail)
        details.add(detail)
    assert details == {"folder: not inside a folder SHAPEMINER_RUN_ROOTS allows"}
    # the masks folder is held to the same roots
    r = post_folder(c, str(a / "photos"), masks=str(roots["outside"] / "secret"))
    assert r.status_code == 403 and r.json()["detail"].startswith("masks:") and str(tmp_path) not in r.text
    assert rec.requests == []  # nothing refused reached the launcher

    allowed = {
        str(a): a,  # a root itself
        str(a / "photos" / "sub"): a / "photos" / "sub",
        str(a / "masks" / ".." / "photos"): a / "photos",  # .. staying inside
        str(a / "alias" / "sub"): a / "photos" / "sub",  # a symlink inside pointing inside
        str(roots["b"] / "set"): roots["b_real"] / "set",  # a root configured through a symlink
        str(roots["b_real"] / "set"): roots["b_real"] / "set",
    }
    for k, (folder, want) in enumerate(allowed.items()):
        r = post_folder(c, folder, masks=str(a / "masks"), name=f"ok-{k}")
        assert r.status_code == 202, (folder, r.text)
        assert rec.requests[-1].folder == str(want.resolve())  # the launcher gets the resolved path
        assert rec.requests[-1].masks == str((a / "masks").resolve())
    # inside a root but not an existing folder: 422
    for folder in (str(a / "missing"), str(a / "file.jpg")):
        r = post_folder(c, folder, name="missing")
        assert r.status_code == 422 and str(tmp_path) not in r.text, (folder, r.text)


def test_folder_runs_are_refused_without_run_roots(tmp_path: Path, roots: dict[str, Path]) -> None:
    rec = RecordingLauncher()
    c = app_client(settings(tmp_path), launcher=rec)
    for folder in (str(roots["a"]), "/", "/root"):
        r = post_folder(c, folder)
        assert r.status_code == 403 and "SHAPEMINER_RUN_ROOTS is empty" in r.json()["detail"], r.text
    assert c.post("/api/runs", json={"prompt": "chair"}, headers=AUTH).status_code == 202  # prompts are not folders
    assert [r.kind for r in rec.requests] == ["prompt"]
    spec = c.get("/openapi.json").json()["paths"]["/api/runs"]["post"]["responses"]
    assert "SHAPEMINER_RUN_ROOTS" in spec["403"]["description"] and "Retry-After" in spec["429"]["headers"]


# ------------------------------------------------------------------------------------- runs in progress


def test_runs_in_progress_are_capped(tmp_path: Path, roots: dict[str, Path]) -> None:
    rec = RecordingLauncher()
    c = app_client(settings(tmp_path, run_roots=str(roots["a"]), api_max_runs=2), launcher=rec)
    assert post_folder(c, str(roots["a"]), name="one").status_code == 202
    assert c.post("/api/runs", json={"prompt": "chair"}, headers=AUTH).status_code == 202
    for body in ({"prompt": "table"}, {"folder": str(roots["a"]), "name": "three"}):
        r = c.post("/api/runs", json=body, headers=AUTH)
        assert r.status_code == 429 and r.headers["retry-after"] == "60", r.text
        assert "at most 2 at once (SHAPEMINER_API_MAX_RUNS)" in r.json()["detail"]
    assert len(rec.requests) == 2
    rec.active = 1  # one run ended
    assert c.post("/api/runs", json={"prompt": "table"}, headers=AUTH).status_code == 202


def test_subprocess_launcher_counts_its_live_processes(
    tmp_path: Path, roots: dict[str, Path], monkeypatch: pytest.MonkeyPatch
) -> None:
    """The real subprocess launcher: its children that have not exited count, finished ones do not."""
    monkeypatch.setattr(
        SubprocessLauncher, "command", lambda self, req: [sys.executable, "-c", "import time; time.sleep(120)"]
    )
    from miner_core.service.app import create_app

    app = create_app(settings(tmp_path, run_roots=str(roots["a"]), api_max_runs=2), environ=dict(os.environ))
    launcher = app.state.ctx.launcher
    assert isinstance(launcher, SubprocessLauncher)
    c = TestClient(app, raise_server_exceptions=False)
    try:
        assert post_folder(c, str(roots["a"]), name="p1").status_code == 202
        assert post_folder(c, str(roots["a"] / "photos"), name="p2").status_code == 202
        assert launcher.in_progress() == 2
        r = post_folder(c, str(roots["a"]), name="p3")
        assert r.status_code == 429 and r.headers["retry-after"] == "60"
        assert "p3" not in launcher.processes
        launcher.processes["p1"].terminate()
        launcher.processes["p1"].wait(30)
        assert launcher.in_progress() == 1
        assert post_folder(c, str(roots["a"]), name="p3").status_code == 202
        assert launcher.in_progress() == 2
    finally:
        for proc in launcher.processes.values():
            if proc.poll() is None:
                proc.terminate()
                proc.wait(30)


def test_prefect_launcher_asks_prefect_for_the_api_runs_in_progress(tmp_path: Path, roots: dict[str, Path]) -> None:
    from miner_core.service.app import create_app

    st = settings(tmp_path, run_roots=str(roots["a"]), api_max_runs=2, run_launcher="auto")
    factory = open_catalogue(st.database_url)
    deps = {"mine-prompt/mine-prompt-chair": "dep-c"}
    env = {"PREFECT_API_URL": "http://prefect.test:4200/api"}
    for active, code in ((2, 429), (5, 429), (1, 202)):
        seen: list[httpx.Request] = []
        launcher = resolve_launcher(LaunchContext(st, factory, env, fake_prefect(seen, deps, active=active)))
        assert isinstance(launcher, PrefectLauncher)
        c = TestClient(create_app(st, factory=factory, launcher=launcher), raise_server_exceptions=False)
        r = c.post("/api/runs", json={"prompt": "chair"}, headers=AUTH)
        assert r.status_code == code, (active, r.text)
        count = seen[0]
        assert count.url.path == "/api/flow_runs/count"
        assert json.loads(count.content) == {"flow_runs": {"tags": {"all_": ["shapeminer-api"]}, "state": {
            "type": {"any_": ["SCHEDULED", "PENDING", "RUNNING", "PAUSED", "CANCELLING"]}}}}  # fmt: skip
        created = [q for q in seen if q.url.path.endswith("/create_flow_run")]
        assert len(created) == (1 if code == 202 else 0)
        if created:
            assert json.loads(created[0].content)["tags"] == ["shapeminer-api"]


# --------------------------------------------------------------------------------------------- start-up


def test_create_app_refuses_placeholder_and_short_tokens(tmp_path: Path) -> None:
    from miner_core.service.app import create_app

    assert len(TOKEN) >= 16
    for bad, what in (("CHANGE_ME", "placeholder"), ("change-me-please-0123456789", "placeholder"),
                      ("short-token-15c", "shorter than 16")):  # fmt: skip
        with pytest.raises(ConfigError, match=what) as e:
            create_app(settings(tmp_path, api_token=bad))
        assert bad not in str(e.value)  # the message names the setting, never the value
    with pytest.raises(ConfigError, match="SHAPEMINER_DATABASE_URL still holds a placeholder"):
        create_app(settings(tmp_path, database_url="postgresql+psycopg://miner:CHANGE_ME@db/catalogue"))
    good = TestClient(create_app(settings(tmp_path)))
    assert good.get("/healthz").status_code == 200
    off = TestClient(create_app(settings(tmp_path, api_token=None)))  # no token: writes disabled
    assert off.post("/api/runs", json={"prompt": "chair"}, headers=AUTH).status_code == 403
    empty = TestClient(create_app(settings(tmp_path, api_token="")))
    assert empty.post("/api/runs", json={"prompt": "chair"}, headers=AUTH).status_code == 403


def test_serve_refuses_a_placeholder_token_before_binding(tmp_path: Path) -> None:
    env = {**os.environ, "SHAPEMINER_API_TOKEN": "CHANGE_ME", "SHAPEMINER_DATABASE_URL": f"sqlite:///{tmp_path}/c.db",
           "SHAPEMINER_STORE_URL": f"file://{tmp_path}/store",
           "SHAPEMINER_DATA_DIR": str(tmp_path / "data")}  # fmt: skip
    env.pop("SHAPEMINER_DEBUG", None)
    for workers in ("1", "2"):
        try:
            r = subprocess.run([sys.executable, "-m", "flows.cli", "serve", "--port", "1", "--workers", workers],
                               capture_output=True, text=True, env=env, timeout=60)  # fmt: skip
        except subprocess.TimeoutExpired:
            pytest.fail(f"shapeminer serve --workers {workers} started with a placeholder token")
        assert r.returncode == 1, (r.stdout, r.stderr)
        assert "SHAPEMINER_API_TOKEN is a placeholder" in r.stderr and "serving" not in r.stderr


# ------------------------------------------------------------------------------- a hand-built catalogue


def _sha(*parts: object) -> str:
    return hashlib.sha256(repr(parts).encode()).hexdigest()


def add_run(s: Session, name: str, prompt: str | None = None, when: datetime | None = None, **kw: Any) -> Run:
    run = Run(name=name, source_kind="prompt" if prompt is not None else "folder", prompt=prompt, status="succeeded",
              started_at=when or datetime(2026, 1, 1, tzinfo=UTC), **kw)  # fmt: skip
    s.add(run)
    s.flush()
    return run


def add_image(s: Session, run: Run, k: int, status: str = "ok", reason: str | None = None, **kw: Any) -> Image:
    im = Image(run_id=run.id, source=f"https://example.org/{run.name}/{k}.jpg", sha256=_sha(run.name, k),
               status=status, reason=reason, **kw)  # fmt: skip
    s.add(im)
    return im


def add_shape(s: Session, run: Run, label: int, loss: float, accepted: bool, size: int = 3, **kw: Any) -> Shape:
    cl = Cluster(run_id=run.id, label=label, threshold=0.5, size=size)
    s.add(cl)
    s.flush()
    sh = Shape(cluster_id=cl.id, reprojection_loss=loss, one_minus_iou=0.1, accepted=accepted,
               field_backend="grid", **kw)  # fmt: skip
    s.add(sh)
    s.flush()
    return sh


RAW_REASONS = [
    ("skipped", "blocked: intranet.corp resolves to non-public address 10.1.2.3"),
    ("skipped", "blocked: cannot resolve db.internal ([Errno -2] Name or service not known)"),
    ("failed", "connection failed (ConnectError: [Errno 111] Connection refused)"),
    ("failed", "timeout (ConnectTimeout)"),
    ("failed", "total timeout (30 s)"),
    ("failed", "redirect loop at http://10.9.8.7/loop"),
    ("failed", "HTTP 404"),
    ("failed", None),
]


def test_failure_reasons_do_not_reveal_the_network(tmp_path: Path) -> None:
    st = settings(tmp_path)
    factory = open_catalogue(st.database_url)
    with factory() as s, s.begin():
        run = add_run(s, "net", prompt="chair")
        for k, (status, reason) in enumerate(RAW_REASONS):
            add_image(s, run, k, status, reason)
        add_image(s, run, 99)
    c = app_client(st, launcher=RecordingLauncher())
    r = c.get("/api/runs/net")
    assert r.status_code == 200
    d = r.json()
    assert [x["reason"] for x in d["skipped"]] == [
        "blocked by the download guard", "blocked by the download guard", "network error", "network error",
        "network error", "redirect loop", "HTTP 404", None,
    ]  # fmt: skip
    assert d["skip_reasons"] == {"network error": 3, "blocked by the download guard": 2, "HTTP 404": 1,
                                 "redirect loop": 1, "unknown": 1}  # fmt: skip
    assert d["skipped_total"] == len(RAW_REASONS) and d["counts"]["images"] == len(RAW_REASONS) + 1
    for leak in ("10.1.2.3", "10.9.8.7", "intranet", "db.internal", "Errno", "refused", "ConnectTimeout", "30 s"):
        assert leak not in r.text, leak
    with factory() as s:  # operators keep the full reason
        kept = s.scalars(select(Image.reason).where(Image.status != "ok").order_by(Image.id)).all()
    assert kept == [reason for _, reason in RAW_REASONS]


def test_run_listings_are_paged(tmp_path: Path) -> None:
    st = settings(tmp_path)
    factory = open_catalogue(st.database_url)
    t0 = datetime(2026, 3, 1, tzinfo=UTC)
    with factory() as s, s.begin():
        many = add_run(s, "many", prompt="chair", when=t0)
        for k in range(130):
            add_image(s, many, k, "failed", f"content type 'text/x-{k:03d}' is not an image")
        for k in range(130, 133):
            add_image(s, many, k)
        for j in range(6):
            add_run(s, f"r{j}", when=t0 + timedelta(hours=j + 1))
    c = app_client(st, launcher=RecordingLauncher())
    d = c.get("/api/runs/many").json()
    assert len(d["skipped"]) == 50 and d["skipped_total"] == 130
    assert (d["skipped_limit"], d["skipped_offset"]) == (50, 0)
    # at most 50 reasons listed, the rest summed, no image lost
    assert len(d["skip_reasons"]) == 51 and d["skip_reasons"]["other reasons"] == 80
    assert sum(d["skip_reasons"].values()) == 130
    seen = []
    for off in range(0, 140, 40):
        page = c.get("/api/runs/many", params={"skipped_limit": 40, "skipped_offset": off}).json()
        assert page["skipped_total"] == 130 and page["skipped_offset"] == off
        seen += [x["file"] for x in page["skipped"]]
    assert seen == [f"https://example.org/many/{k}.jpg" for k in range(130)]
    assert len(c.get("/api/runs/many", params={"skipped_limit": 200}).json()["skipped"]) == 130
    for bad in ({"skipped_limit": 201}, {"skipped_limit": 0}, {"skipped_offset": -1}):
        assert c.get("/api/runs/many", params=bad).status_code == 422, bad

    names = [f"r{j}" for j in reversed(range(6))] + ["many"]  # newest first
    body = c.get("/api/runs").json()
    assert [x["name"] for x in body["items"]] == names and body["total"] == 7
    listed = []
    for off in range(0, 8, 3):
        page = c.get("/api/runs", params={"limit": 3, "offset": off}).json()
        assert page["total"] == 7 and page["limit"] == 3 and page["offset"] == off and len(page["items"]) <= 3
        listed += page["items"]
    assert [x["name"] for x in listed] == names
    assert next(x for x in listed if x["name"] == "many")["images"] == 133
    for bad in ({"limit": 201}, {"limit": 0}, {"offset": -1}):
        assert c.get("/api/runs", params=bad).status_code == 422, bad
    spec = c.get("/openapi.json").json()
    limit = next(p for p in spec["paths"]["/api/runs"]["get"]["parameters"] if p["name"] == "limit")
    assert limit["schema"]["maximum"] == 200
    assert {"total", "limit", "offset"} <= set(spec["components"]["schemas"]["RunList"]["required"])
    assert "skipped_total" in spec["components"]["schemas"]["RunDetail"]["required"]


# ------------------------------------------------------------------------------------------ statistics


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def catalogue_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """An empty catalogue: a SQLite file, or a PostgreSQL database of this test alone (migrated)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path}/stats.db"
        return
    with scratch_database(PG_ADMIN_URL, "shapeminer_sec", migrate=True) as url:
        yield url


# losses on and around every bin edge, and values no bin holds (negative, infinite)
LOSSES = [0.0, 0.01, 0.05, 0.0499999, 0.1, 0.15, 0.19, 0.2, 0.3, 0.4, 0.6, 0.8, 0.999, 1.0, 2.5, 1e300, -0.1, math.inf]


def naive_stats(factory: sessionmaker[Session]) -> list[dict[str, Any]]:
    """The statistics as the service computed them before: every shape loaded and counted in Python."""
    with factory() as s:
        runs = {r.id: r.prompt for r in s.scalars(select(Run))}
        images = [im.run_id for im in s.scalars(select(Image))]
        clusters = {cl.id: cl.run_id for cl in s.scalars(select(Cluster))}
        shapes = [(clusters[sh.cluster_id], sh.reprojection_loss, sh.accepted) for sh in s.scalars(select(Shape))]
    out = []
    for prompt in sorted(set(runs.values()), key=lambda p: (p is not None, p or "")):
        ids = {rid for rid, p in runs.items() if p == prompt}
        losses = [float(loss) for rid, loss, _ in shapes if rid in ids]
        hist = [{"lo": lo, "hi": None if math.isinf(hi) else hi, "count": sum(lo <= v < hi for v in losses)}
                for lo, hi in itertools.pairwise(queries.ERROR_BIN_EDGES)]  # fmt: skip
        out.append({"prompt": prompt, "runs": len(ids), "images": sum(rid in ids for rid in images),
                    "clusters": sum(rid in ids for rid in clusters.values()),
                    "accepted": sum(bool(a) for rid, _, a in shapes if rid in ids), "shapes": len(losses),
                    "error_histogram": hist})  # fmt: skip
    return out


def test_stats_are_sql_aggregates_equal_to_the_naive_count(catalogue_url: str, tmp_path: Path) -> None:
    factory = open_catalogue(catalogue_url)
    prompts = ["chair", "chair", "Chair", "table", None, None, "lamp", "zebra stool", "empty"]
    with factory() as s, s.begin():
        k = 0
        for j, prompt in enumerate(prompts):
            run = add_run(s, f"run-{j}", prompt=prompt)
            if prompt == "empty":
                continue  # a run with nothing filed
            for i in range(j + 2):
                add_image(s, run, i, "ok" if i % 3 else "failed")
            for label in range(j % 4 + 1):
                loss = LOSSES[k % len(LOSSES)]
                k += 1
                add_shape(s, run, label, loss, accepted=loss <= 0.0677)
    statements: list[str] = []

    def record(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        statements.append(" ".join(statement.split()).upper())

    engine = factory.kw["bind"]
    event.listen(engine, "before_cursor_execute", record)
    try:
        got = queries.catalogue_stats(factory)
    finally:
        event.remove(engine, "before_cursor_execute", record)
    # aggregated by the database: no statement hands back rows of shapes or images one by one
    assert statements and all("GROUP BY" in st for st in statements), statements
    want = naive_stats(factory)
    assert got == want
    assert [p["prompt"] for p in got] == [None, "Chair", "chair", "empty", "lamp", "table", "zebra stool"]
    chair = next(p for p in got if p["prompt"] == "chair")
    assert chair["runs"] == 2 and chair["shapes"] == 3
    assert sum(p["shapes"] for p in got) == k and k > len(LOSSES)  # every loss used, some twice
    binned = sum(b["count"] for p in got for b in p["error_histogram"])
    assert binned == k - sum(1 for i in range(k) if LOSSES[i % len(LOSSES)] in (-0.1, math.inf))
    c = app_client(settings(tmp_path, database_url=catalogue_url), factory=factory, launcher=RecordingLauncher())
    assert c.get("/api/stats").json() == {"prompts": want}


# ----------------------------------------------------------------------------------------------- caches


def test_lru_holds_its_byte_budget() -> None:
    cache: LRU[int, bytes] = LRU(100, max_bytes=350)
    made: list[int] = []

    def make(k: int, n: int = 100) -> bytes:
        made.append(k)
        return bytes([k % 256]) * n

    for k in range(10):
        assert cache.get(k, lambda k=k: make(k)) == bytes([k]) * 100
        assert cache.nbytes <= 350
    assert len(cache) == 3 and cache.nbytes == 300
    cache.get(7, lambda: make(-1))  # a hit: not made again, and now the most recent
    assert made[-1] == 9
    cache.get(10, lambda: make(10))
    assert cache.get(7, lambda: make(-1)) == bytes([7]) * 100 and made[-1] == 10  # 8 was dropped, not 7
    assert cache.get(8, lambda: make(8)) and made[-1] == 8
    big = cache.get(11, lambda: make(11, 351))  # alone over the budget: returned, never kept
    assert len(big) == 351 and cache.nbytes <= 350 and cache.get(11, lambda: make(11, 351)) and made[-2:] == [11, 11]
    entries: LRU[int, bytes] = LRU(2)  # no byte budget: bounded by entries alone
    for k in range(5):
        entries.get(k, lambda k=k: bytes(1000 * k))
    assert len(entries) == 2


def test_the_overlay_cache_is_bounded_in_bytes(mined_sqlite: Mined) -> None:
    from miner_core.service.app import create_app

    app = create_app(mined_sqlite.settings(api_token=TOKEN))
    ctx: ServiceContext = app.state.ctx
    assert ctx.overlays.max_bytes == OVERLAY_CACHE_BYTES == 64 * 2**20
    c = TestClient(app, raise_server_exceptions=False)
    urls = []
    for it in c.get("/api/shapes", params={"limit": 200}).json()["items"]:
        urls += [im["overlay_url"] for im in c.get(it["url"]).json()["images"] if im["overlay_url"]]
    assert len(urls) >= 4
    sizes = [len(c.get(u).content) for u in urls]
    assert len(ctx.overlays) == len(urls) and ctx.overlays.nbytes == sum(sizes)
    budget = sum(sorted(sizes)[-2:]) + 1  # room for about two overlays
    ctx.overlays = LRU(4096, max_bytes=budget)
    for u in urls:
        assert c.get(u).status_code == 200
        assert ctx.overlays.nbytes <= budget
    assert 1 <= len(ctx.overlays) < len(urls)


def test_converted_meshes_are_cached(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from miner_core.io import meshes as mesh_io

    st = settings(tmp_path)
    factory = open_catalogue(st.database_url)
    store = open_store(st.store_url)
    box = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    key = store.put(mesh_io.encode_mesh(box, "ply"), "meshes", ".ply")
    with factory() as s, s.begin():
        sid = add_shape(s, add_run(s, "m"), 0, 0.05, True, mesh_keys={"ply": key}).id
    calls: list[str] = []
    real = mesh_io.encode_mesh

    def counting(mesh: trimesh.Trimesh, fmt: str) -> bytes:
        calls.append(fmt)
        return real(mesh, fmt)

    monkeypatch.setattr(mesh_io, "encode_mesh", counting)
    app_ = app_client(st, launcher=RecordingLauncher())
    first = app_.get(f"/api/shapes/{sid}/mesh.glb")
    assert first.status_code == 200 and calls == ["glb"]
    second = app_.get(f"/api/shapes/{sid}/mesh.glb")
    assert second.status_code == 200 and second.content == first.content and calls == ["glb"]  # not reconverted
    assert app_.get(f"/api/shapes/{sid}/mesh.obj").status_code == 200 and calls == ["glb", "obj"]
    assert app_.get(f"/api/shapes/{sid}/mesh.ply").content == store.get(key) and calls == ["glb", "obj"]  # stored
    monkeypatch.setattr(mesh_io, "encode_mesh", real)
    assert first.content == queries.shape_mesh_bytes(factory, store, sid, "glb")  # as `shapes export` makes it
    ctx: ServiceContext = app_.app.state.ctx
    assert ctx.converted.max_bytes == 64 * 2**20 and ctx.converted.nbytes == len(first.content) + len(
        app_.get(f"/api/shapes/{sid}/mesh.obj").content
    )
    mesh = trimesh.load(io.BytesIO(second.content), file_type="glb", force="mesh")
    assert len(mesh.faces) == len(box.faces)
    assert app_.get("/api/shapes/999999/mesh.glb").status_code == 404


# ------------------------------------------------------------------------------ metrics, keys, environment


def test_metrics_method_label_is_bounded(tmp_path: Path) -> None:
    c = app_client(settings(tmp_path), launcher=RecordingLauncher())
    assert c.request("FOO", "/api/shapes").status_code == 405
    assert c.request("BREW", "/nowhere").status_code == 404
    c.get("/api/shapes")
    text = c.get("/metrics").text
    assert 'method="other",route="/api/shapes",status="405"' in text
    assert 'method="other",route="unmatched",status="404"' in text
    assert 'method="GET",route="/api/shapes",status="200"' in text
    assert "FOO" not in text and "BREW" not in text


def test_the_child_environment_has_no_api_token_under_any_case(tmp_path: Path) -> None:
    st = settings(tmp_path)
    environ = {
        "shapeminer_api_token": "lower",
        "SHAPEMINER_API_TOKEN": "upper",
        "ShapeMiner_Api_Token": "mixed",
        "SHAPEMINER_S3_SECRET_ACCESS_KEY": "kept",
        "PATH": "/usr/bin",
        "shapeminer_api_token_file": "other",
    }
    env = SubprocessLauncher(LaunchContext(st, open_catalogue(st.database_url), environ)).environment()
    assert not [k for k in env if k.upper() == "SHAPEMINER_API_TOKEN"]
    assert "lower" not in env.values() and "upper" not in env.values() and "mixed" not in env.values()
    assert env["SHAPEMINER_S3_SECRET_ACCESS_KEY"] == "kept" and env["PATH"] == "/usr/bin"
    assert env["shapeminer_api_token_file"] == "other"  # another variable, left alone
    assert env["SHAPEMINER_DATABASE_URL"] == st.database_url
