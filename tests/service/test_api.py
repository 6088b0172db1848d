"""The JSON API against catalogues filled by a real mining run (SQLite and PostgreSQL): every value
checked against the rows the run filed, meshes against ``shapes export``, hostile requests answered 4xx."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from fastapi.testclient import TestClient
from PIL import Image as PILImage
from sqlalchemy import func, select

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.models import Cluster, Image, Pose, Review, Shape
from miner_core.store.schemes import open_store
from tests.cli.runner import run as cli
from tests.service.conftest import RUN, TOKEN, Mined


def rows(mined: Mined) -> dict[str, list]:
    factory = open_catalogue(mined.database_url)
    with factory() as s:
        return {
            "shapes": list(s.scalars(select(Shape).order_by(Shape.id))),
            "clusters": list(s.scalars(select(Cluster))),
            "images": list(s.scalars(select(Image))),
            "poses": list(s.scalars(select(Pose))),
        }


def all_pages(client: TestClient, **params: object) -> list[dict]:
    """Every item of a listing, following next_cursor one row at a time."""
    out: list[dict] = []
    cursor = None
    for _ in range(1000):
        p = {**params, "limit": 1, **({"cursor": cursor} if cursor else {})}
        r = client.get("/api/shapes", params=p)
        assert r.status_code == 200, r.text
        body = r.json()
        out += body["items"]
        cursor = body["next_cursor"]
        if cursor is None:
            return out
    raise AssertionError("paging did not end")


def test_the_run_filed_shapes(mined: Mined) -> None:
    assert mined.summary["shapes"] >= 2, mined.summary  # paging below needs at least two pages
    assert len(rows(mined)["shapes"]) == mined.summary["shapes"]


@pytest.mark.parametrize("sort", ["error", "-error", "date", "-date"])
def test_paging_by_cursor_returns_every_shape_once_in_order(client: TestClient, mined: Mined, sort: str) -> None:
    shapes = rows(mined)["shapes"]
    items = all_pages(client, sort=sort)
    ids = [it["id"] for it in items]
    assert sorted(ids) == [sh.id for sh in shapes] and len(set(ids)) == len(ids)
    key = {"error": lambda sh: (sh.reprojection_loss, sh.id), "date": lambda sh: (sh.created_at, sh.id)}[
        sort.lstrip("-")
    ]
    want = [sh.id for sh in sorted(shapes, key=key, reverse=sort.startswith("-"))]
    assert ids == want
    assert client.get("/api/shapes", params={"sort": sort}).json()["total"] == len(shapes)


def test_paging_by_offset(client: TestClient, mined: Mined) -> None:
    n = len(rows(mined)["shapes"])
    seen = []
    for off in range(0, n + 2):
        body = client.get("/api/shapes", params={"limit": 1, "offset": off}).json()
        assert body["total"] == n and body["offset"] == off
        seen += [it["id"] for it in body["items"]]
    assert sorted(seen) == sorted({*seen}) and len(seen) == n


def test_filters_match_the_rows(client: TestClient, mined: Mined) -> None:
    shapes = rows(mined)["shapes"]
    acc = [sh.id for sh in shapes if sh.accepted]
    body = client.get("/api/shapes", params={"accepted": "true", "limit": 200}).json()
    assert sorted(it["id"] for it in body["items"]) == sorted(acc) and body["total"] == len(acc)
    body = client.get("/api/shapes", params={"accepted": "false", "limit": 200}).json()
    assert body["total"] == len(shapes) - len(acc)
    cut = sorted(sh.reprojection_loss for sh in shapes)[0]
    body = client.get("/api/shapes", params={"max_error": cut}).json()
    assert body["total"] == sum(sh.reprojection_loss <= cut for sh in shapes) >= 1
    assert client.get("/api/shapes", params={"run": RUN}).json()["total"] == len(shapes)
    assert client.get("/api/shapes", params={"run": "other"}).json()["total"] == 0
    assert client.get("/api/shapes", params={"prompt": "chair"}).json()["total"] == 0  # a folder run has no prompt


@pytest.mark.parametrize("evil", ["' OR 1=1 --", "%", "_", "x'; DROP TABLE shapes; --", '" OR ""="', "\\", "%' --"])
def test_injection_strings_are_plain_text(client: TestClient, mined: Mined, evil: str) -> None:
    for field in ("prompt", "run"):
        r = client.get("/api/shapes", params={field: evil})
        assert r.status_code == 200 and r.json()["total"] == 0, (field, evil, r.text)
    assert client.get(f"/api/runs/{evil.replace('%', '%25')}").status_code in (404, 422)
    assert len(rows(mined)["shapes"]) == mined.summary["shapes"]  # nothing dropped


def test_shape_detail_matches_the_rows(client: TestClient, mined: Mined) -> None:
    r = rows(mined)
    assert all(sh.views_disagreeing is not None for sh in r["shapes"])  # every mined shape is checked
    for sh in r["shapes"]:
        d = client.get(f"/api/shapes/{sh.id}").json()
        assert d["reprojection_loss"] == sh.reprojection_loss and d["accepted"] == sh.accepted
        assert d["views_disagreeing"] == sh.views_disagreeing and d["rejected_reason"] == sh.rejected_reason
        cl = next(c for c in r["clusters"] if c.id == sh.cluster_id)
        assert d["cluster"]["id"] == cl.id and d["cluster"]["size"] == cl.size and d["cluster"]["label"] == cl.label
        poses = {p.image_id: p for p in r["poses"] if p.shape_id == sh.id}
        assert {im["image_id"] for im in d["images"]} == set(poses) and poses
        for im in d["images"]:
            p = poses[im["image_id"]]
            assert im["R"] == p.R and im["t"] == p.t and im["K"] == p.K  # float64 exact through JSON
            assert im["reprojection_loss"] == p.reprojection_loss
            assert im["file"].startswith("img_") and "/" not in im["file"]
        assert len(d["thumbnail_urls"]) == len(sh.thumbnail_keys) >= 1
        assert set(d["formats"]) == {"glb", "ply", "obj"}


@pytest.mark.parametrize("fmt", ["glb", "ply", "obj"])
def test_mesh_download_equals_shapes_export(client: TestClient, mined: Mined, fmt: str, tmp_path: Path) -> None:
    sh = rows(mined)["shapes"][0]
    r = client.get(f"/api/shapes/{sh.id}/mesh.{fmt}")
    assert r.status_code == 200
    out = tmp_path / f"exported.{fmt}"
    res = cli("shapes", "export", str(sh.id), "--format", fmt, "--out", str(out), env=mined.env)
    assert res.returncode == 0, res.stderr
    assert r.content == out.read_bytes()
    mesh = trimesh.load(io.BytesIO(r.content), file_type=fmt, force="mesh")
    assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 0
    if fmt in sh.mesh_keys:  # streamed from the store as stored
        assert r.content == open_store(mined.store_url).get(sh.mesh_keys[fmt])


def test_thumbnails_images_and_overlays(client: TestClient, mined: Mined) -> None:
    store = open_store(mined.store_url)
    sh = rows(mined)["shapes"][0]
    r = client.get(f"/api/shapes/{sh.id}/thumbnail.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content == store.get(sh.thumbnail_keys[0])
    for k, key in enumerate(sh.thumbnail_keys):
        assert client.get(f"/api/shapes/{sh.id}/thumbnails/{k}.png").content == store.get(key)
    assert client.get(f"/api/shapes/{sh.id}/thumbnails/{len(sh.thumbnail_keys)}.png").status_code == 404
    d = client.get(f"/api/shapes/{sh.id}").json()
    im = d["images"][0]
    raw = client.get(im["image_url"])
    assert raw.status_code == 200 and raw.headers["content-type"] == "image/jpeg"
    ov = client.get(im["overlay_url"])
    assert ov.status_code == 200
    over = np.asarray(PILImage.open(io.BytesIO(ov.content)).convert("RGB"))
    orig = np.asarray(PILImage.open(io.BytesIO(raw.content)).convert("RGB"))
    assert over.shape == orig.shape
    changed = np.abs(over.astype(int) - orig.astype(int)).sum(axis=2) > 10
    assert 0.02 < changed.mean() < 0.9  # the silhouette is drawn, not the whole image
    other = next(i for i in rows(mined)["images"] if i.cluster_id != sh.cluster_id)
    assert client.get(f"/api/shapes/{sh.id}/images/{other.id}/overlay.png").status_code == 404


def test_clusters_runs_and_stats(client: TestClient, mined: Mined) -> None:
    r = rows(mined)
    for cl in r["clusters"]:
        d = client.get(f"/api/clusters/{cl.id}").json()
        members = sorted(im.id for im in r["images"] if im.cluster_id == cl.id)
        assert [im["id"] for im in d["images"]] == members and d["size"] == cl.size
    runs = client.get("/api/runs").json()["items"]
    assert [x["name"] for x in runs] == [RUN]
    assert runs[0]["images"] == len(r["images"]) and runs[0]["shapes"] == len(r["shapes"])
    d = client.get(f"/api/runs/{RUN}").json()
    assert d["status"] == "succeeded" and d["counts"]["images"] == len(r["images"])
    assert d["counts"]["clusters"] == len(r["clusters"]) and d["counts"]["shapes"] == len(r["shapes"])
    assert d["counts"]["accepted"] == sum(sh.accepted for sh in r["shapes"]) == mined.summary["accepted"]
    assert d["timings"]["wall_s"] is not None and d["timings"]["reconstruction_s"]
    assert d["recorded_counts"]["shapes"] == mined.summary["shapes"]
    stats = client.get("/api/stats").json()["prompts"]
    assert len(stats) == 1 and stats[0]["prompt"] is None
    assert stats[0]["shapes"] == len(r["shapes"]) and stats[0]["images"] == len(r["images"])
    assert sum(b["count"] for b in stats[0]["error_histogram"]) == len(r["shapes"])


def test_no_internal_paths_or_secrets_in_responses(mined: Mined) -> None:
    from miner_core.service.app import create_app

    app = create_app(mined.settings(api_token=TOKEN, s3_secret_access_key="s3-secret-xyz"))
    c = TestClient(app, raise_server_exceptions=False)
    sh = rows(mined)["shapes"][0]
    urls = ["/api/shapes", f"/api/shapes/{sh.id}", f"/api/clusters/{sh.cluster_id}", "/api/runs", f"/api/runs/{RUN}",
            "/api/stats", "/openapi.json", "/readyz", "/metrics", "/", f"/shapes/{sh.id}", "/ops",
            "/api/shapes/999999", "/api/runs/nope"]  # fmt: skip
    for u in urls:
        text = c.get(u).text
        assert str(mined.tmp) not in text and str(mined.world) not in text, u
        assert TOKEN not in text and "s3-secret-xyz" not in text, u


def test_reviews_need_the_token(mined: Mined) -> None:
    from miner_core.service.app import create_app

    sh = rows(mined)["shapes"][0]
    body = {"decision": "reject", "note": "legs missing"}
    off = TestClient(create_app(mined.settings()), raise_server_exceptions=False)
    assert (
        off.post(f"/api/shapes/{sh.id}/review", json=body, headers={"Authorization": f"Bearer {TOKEN}"}).status_code
        == 403
    )
    c = TestClient(create_app(mined.settings(api_token=TOKEN)), raise_server_exceptions=False)
    assert c.post(f"/api/shapes/{sh.id}/review", json=body).status_code == 401
    assert c.post(f"/api/shapes/{sh.id}/review", json=body, headers={"Authorization": "Bearer nope"}).status_code == 401
    assert c.post(f"/api/shapes/{sh.id}/review", json=body, headers={"Authorization": "Basic eDp5"}).status_code == 401
    factory = open_catalogue(mined.database_url)
    with factory() as s:
        before = s.scalar(select(func.count()).select_from(Review))
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = c.post(f"/api/shapes/{sh.id}/review", json=body, headers=auth)
    assert r.status_code == 201, r.text
    with factory() as s:
        rv = s.scalars(select(Review).order_by(Review.id.desc())).first()
        assert s.scalar(select(func.count()).select_from(Review)) == before + 1
    assert rv is not None and rv.shape_id == sh.id and rv.decision == "reject" and rv.note == "legs missing"
    assert rv.created_at is not None
    d = c.get(f"/api/shapes/{sh.id}").json()
    assert d["review"]["id"] == rv.id and d["review"]["decision"] == "reject"
    assert c.post("/api/shapes/999999/review", json=body, headers=auth).status_code == 404
    assert c.post(f"/api/shapes/{sh.id}/review", json={"decision": "maybe"}, headers=auth).status_code == 422
    assert (
        c.post(f"/api/shapes/{sh.id}/review", json={"decision": "accept", "note": "x" * 5000}, headers=auth).status_code
        == 422
    )
    assert c.post("/api/runs", json={"prompt": "chair"}).status_code == 401
    assert off.post("/api/runs", json={"prompt": "chair"}).status_code == 403


HOSTILE = [
    "/api/shapes/..%2F..%2Fetc%2Fpasswd",
    "/api/shapes/../../etc/passwd",
    "/api/shapes/%2e%2e/mesh.glb",
    "/api/shapes/1/mesh.glb%00.txt",
    "/api/shapes/1/mesh.exe",
    "/api/shapes/1/mesh.%2e%2e%2fglb",
    "/api/shapes/-1",
    "/api/shapes/0",
    "/api/shapes/99999999999999999999",
    "/api/shapes/2147483648",
    "/api/shapes/1e3",
    "/api/shapes/999999",
    "/api/shapes/999999/mesh.glb",
    "/api/shapes/999999/thumbnail.png",
    "/api/shapes/1/thumbnails/-1.png",
    "/api/shapes/1/thumbnails/99999.png",
    "/api/shapes/1/images/999999/overlay.png",
    "/api/images/999999/content",
    "/api/clusters/..%2f1",
    "/api/clusters/999999",
    "/api/runs/..%2F..%2Fetc",
    "/api/runs/%00",
    "/api/runs/" + "a" * 300,
    "/api/shapes?limit=1000000000",
    "/api/shapes?limit=0",
    "/api/shapes?limit=-5",
    "/api/shapes?offset=-1",
    "/api/shapes?offset=10000000000000",
    "/api/shapes?max_error=nan",
    "/api/shapes?max_error=inf",
    "/api/shapes?max_error=-1",
    "/api/shapes?accepted=maybe",
    "/api/shapes?sort=id;DROP",
    "/api/shapes?cursor=not-a-cursor",
    "/api/shapes?cursor=eyJzIjoiZXJyb3IiLCJ2IjoibmFuIiwiaSI6MX0",
    "/api/shapes?cursor=eyJzIjoiZGF0ZSIsInYiOiJ4IiwiaSI6MX0&sort=date",
    "/api/shapes?prompt=%00",
    "/api/shapes?prompt=" + "x" * 500,
    "/static/..%2f..%2fsettings.py",
    "/static/../app.py",
    "/shapes/abc",
    "/?page=0",
    "/?max_error=abc",
]


def test_hostile_requests_get_4xx(client: TestClient) -> None:
    for url in HOSTILE:
        r = client.get(url)
        assert 400 <= r.status_code < 500, (url, r.status_code, r.text[:200])
        assert r.headers["content-type"].startswith("application/json") or r.status_code == 404, url
    for body in [b"{", b"[]", b'{"decision": "accept", "extra": 1}', b"\xff\xfe"]:
        r = client.post("/api/shapes/1/review", content=body,
                        headers={"Authorization": f"Bearer {TOKEN}", "Content-Type": "application/json"})  # fmt: skip
        assert r.status_code == 422, (body, r.status_code)
    for body in [{}, {"folder": "/x", "prompt": "y"}, {"prompt": "  "}, {"prompt": "chair", "name": "../../etc"},
                 {"prompt": "chair", "deployment": "../x"}, {"folder": "/tmp"}]:  # fmt: skip
        r = client.post("/api/runs", json=body, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 422, (body, r.status_code, r.text)
    # outside SHAPEMINER_RUN_ROOTS, existing or not: refused alike, before any launcher runs
    for folder in ["/nonexistent/folder", "/etc", "/"]:
        r = client.post("/api/runs", json={"folder": folder, "name": "a"}, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 403 and "SHAPEMINER_RUN_ROOTS" in r.json()["detail"], (folder, r.text)


def test_health_ready_metrics(client: TestClient, mined: Mined) -> None:
    assert client.get("/healthz").json() == {"status": "ok"}
    ready = client.get("/readyz").json()
    assert {k: ready[k] for k in ("status", "database", "store")} == {"status": "ok", "database": "ok", "store": "ok"}
    # the configured source, unconfigured, is named with why (and does not make the service unready)
    assert ready["sources"]["captions"]["status"] == "unavailable"
    assert "SHAPEMINER_CAPTION_INDEX" in ready["sources"]["captions"]["detail"]
    client.get("/api/shapes")
    text = client.get("/metrics").text
    r = rows(mined)
    assert f"shapeminer_shapes {float(len(r['shapes']))}" in text
    assert f"shapeminer_shapes_accepted {float(sum(sh.accepted for sh in r['shapes']))}" in text
    assert 'shapeminer_runs{status="succeeded"} 1.0' in text
    assert 'shapeminer_http_request_duration_seconds_count{method="GET",route="/api/shapes",status="200"}' in text


def test_readyz_says_which_backend_is_down(mined_sqlite: Mined) -> None:
    from miner_core.service.app import create_app

    class DownStore:
        url = "file://down"

        def exists(self, key: str) -> bool:
            raise OSError("disk gone")

    app = create_app(mined_sqlite.settings(), store=DownStore())  # type: ignore[arg-type]
    r = TestClient(app).get("/readyz")
    assert r.status_code == 503 and {k: r.json()[k] for k in ("status", "database", "store")} == {
        "status": "unavailable", "database": "ok", "store": "unavailable"}  # fmt: skip
    bad = create_app(mined_sqlite.settings(database_url="postgresql+psycopg://u:pw@127.0.0.1:1/x"),
                     factory=__import__("sqlalchemy.orm", fromlist=["sessionmaker"]).sessionmaker(
                         __import__("miner_core.catalogue.db", fromlist=["make_engine"]).make_engine(
                             "postgresql+psycopg://u:pw@127.0.0.1:1/x")))  # fmt: skip
    c = TestClient(bad, raise_server_exceptions=False)
    r = c.get("/readyz")
    assert r.status_code == 503 and r.json()["database"] == "unavailable"
    r = c.get("/api/shapes")
    assert r.status_code == 503 and r.json() == {"detail": "catalogue or store unavailable"} and "pw" not in r.text


def test_cors_off_by_default_and_on_when_configured(mined_sqlite: Mined) -> None:
    from miner_core.service.app import create_app

    hdr = {"Origin": "https://evil.example"}
    r = TestClient(create_app(mined_sqlite.settings())).get("/api/shapes", headers=hdr)
    assert "access-control-allow-origin" not in r.headers
    app = create_app(mined_sqlite.settings(cors_origins="https://gallery.example"))
    r = TestClient(app).get("/api/shapes", headers={"Origin": "https://gallery.example"})
    assert r.headers["access-control-allow-origin"] == "https://gallery.example"
    assert "access-control-allow-origin" not in TestClient(app).get("/api/shapes", headers=hdr).headers


def test_openapi_documents_the_api(client: TestClient) -> None:
    spec = client.get("/openapi.json").json()
    for path in ["/api/shapes", "/api/shapes/{shape_id}", "/api/shapes/{shape_id}/mesh.{fmt}",
                 "/api/shapes/{shape_id}/thumbnail.png", "/api/clusters/{cluster_id}", "/api/runs", "/api/runs/{name}",
                 "/api/stats", "/healthz", "/readyz", "/metrics", "/api/shapes/{shape_id}/review"]:  # fmt: skip
        assert path in spec["paths"], path
    limit = next(p for p in spec["paths"]["/api/shapes"]["get"]["parameters"] if p["name"] == "limit")
    assert limit["schema"]["maximum"] == 200
    assert "HTTPBearer" in json.dumps(spec["components"]["securitySchemes"])
    assert client.get("/docs").status_code == 404  # the docs page would load scripts from a CDN


@pytest.mark.postgres
def test_recovers_after_the_database_drops_its_connections(mined: Mined) -> None:
    """No pre-ping (one round trip less per request): when PostgreSQL ends the service's connections (a
    restart, a failover), at most one request fails, as a 503 and never a 500, and the next ones succeed."""
    if mined.backend != "postgres":
        pytest.skip("PostgreSQL terminates connections; a SQLite file has none")
    from sqlalchemy import create_engine, text

    from miner_core.service.app import create_app

    with TestClient(create_app(mined.settings()), raise_server_exceptions=False) as c:
        assert c.get("/api/shapes").status_code == 200  # a pooled connection now exists
        db = mined.database_url.rsplit("/", 1)[1]
        admin = create_engine(mined.database_url.rsplit("/", 1)[0] + "/test", isolation_level="AUTOCOMMIT")
        with admin.connect() as conn:
            killed = conn.execute(
                text("SELECT count(pg_terminate_backend(pid)) FROM pg_stat_activity WHERE datname = :d "
                     "AND pid <> pg_backend_pid()"), {"d": db},
            ).scalar()  # fmt: skip
        admin.dispose()
        assert killed and killed >= 1
        codes = [c.get("/api/shapes").status_code for _ in range(5)]
    assert codes.count(503) <= 1 and set(codes) <= {200, 503} and codes[-1] == 200, codes
