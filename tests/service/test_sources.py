"""Prompt sources in the service: the acquisition yield per source on the ops page and in the run views, a
failed run's reason, each image's licence and credit in the API and on the shape page, the configured
sources in ``/readyz``, and source names checked when a run is asked for."""

from __future__ import annotations

from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
from fastapi.testclient import TestClient
from sqlalchemy import select

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.filing import ImageRecord, ensure_run, file_images
from miner_core.catalogue.models import Image, Pose, Run
from miner_core.pipeline.mining import fail_run
from tests.service.conftest import Mined
from tests.service.test_security import AUTH, RecordingLauncher, app_client, settings

YIELDS = {
    "wikimedia": {"asked": 300, "named": 120, "ok": 90, "duplicate": 10, "skipped": 5, "failed": 15},
    "openverse": {
        "asked": 100,
        "named": 0,
        "error": "https://api.openverse.org/v1/images/: HTTP 429 (Retry-After 3600 s)",
    },
}


def _catalogue(tmp_path: Path) -> str:
    db = f"sqlite:///{tmp_path}/c.db"
    factory = open_catalogue(db)
    run_id = ensure_run(factory, "chair-2026-12-14", "prompt", prompt="chair")
    rec = ImageRecord(source="https://upload.wikimedia.org/a.jpg", sha256="a" * 64, licence="CC BY-SA 4.0",
                      attribution="<a href='x'>Jane &amp; Doe</a>")  # fmt: skip
    file_images(factory, run_id, [rec])
    with factory() as s, s.begin():
        run = s.scalars(select(Run).where(Run.id == run_id)).one()
        run.status, run.counts = "succeeded", {"images": 1, "acquisition": YIELDS}
    fail_run(db, "chair-2026-12-15", "prompt", "acquire",
             "no image acquired: wikimedia answered no image; openverse failed (HTTP 503)", prompt="chair",
             counts={"acquisition": {"wikimedia": {"asked": 300, "named": 0}}})  # fmt: skip
    return db


def test_ops_and_run_views_show_the_yield_per_source_and_why_a_run_failed(tmp_path: Path) -> None:
    db = _catalogue(tmp_path)
    c = app_client(settings(tmp_path, database_url=db, prompt_source="captions"), launcher=RecordingLauncher())
    ops = c.get("/ops").text
    table = ops[ops.index('id="source-yields"') : ops.index("</table>", ops.index('id="source-yields"'))]
    # wikimedia over both runs: 2 runs, 600 asked, 120 named, 90 ok -> 75 %; openverse: 1 run, its 429
    assert "<td>wikimedia</td><td>2</td><td>600</td><td>120</td><td>90</td><td>10</td>" in table
    assert "<td>75%</td>" in table and "HTTP 429 (Retry-After 3600 s)" in table
    assert "<td>openverse</td><td>1</td><td>100</td><td>0</td>" in table
    assert "acquire: no image acquired: wikimedia answered no image" in ops  # the failed run says why

    runs = {r["name"]: r for r in c.get("/api/runs").json()["items"]}
    assert runs["chair-2026-12-15"]["status"] == "failed"
    assert runs["chair-2026-12-15"]["failure"].startswith("acquire: no image acquired")
    assert runs["chair-2026-12-14"]["failure"] is None
    detail = c.get("/api/runs/chair-2026-12-14").json()
    assert detail["acquisition"] == YIELDS and detail["failure"] is None
    failed = c.get("/api/runs/chair-2026-12-15").json()
    assert failed["failure"] == {"stage": "acquire", "reason": "no image acquired: wikimedia answered no image; "
                                 "openverse failed (HTTP 503)"}  # fmt: skip


def test_readyz_names_the_configured_sources_that_answer(tmp_path: Path) -> None:
    pq.write_table(
        pa.Table.from_pylist([{"url": "https://x.example/1.jpg", "caption": "a chair"}]), tmp_path / "c.parquet"
    )
    st = settings(tmp_path, prompt_source="captions:50,clip-retrieval:50", caption_index=str(tmp_path / "c.parquet"))
    body = app_client(st, launcher=RecordingLauncher()).get("/readyz")
    assert body.status_code == 200  # a source that does not answer leaves the catalogue ready
    sources = body.json()["sources"]
    assert sources["captions"]["status"] == "ok" and "1 rows in 1 parquet file" in sources["captions"]["detail"]
    assert sources["clip-retrieval"]["status"] == "unavailable"
    assert "SHAPEMINER_KNN_ENDPOINT" in sources["clip-retrieval"]["detail"]


def test_a_run_asked_for_with_an_unknown_source_is_refused_at_once(tmp_path: Path) -> None:
    rec = RecordingLauncher()
    c = app_client(settings(tmp_path), launcher=rec)
    for bad in ("laion", "wikimedia:0", "wikimedia:x", "wikimedia,", "WIKIMEDIA"):  # refused by the schema itself
        r = c.post("/api/runs", json={"prompt": "chair", "source": bad}, headers=AUTH)
        assert r.status_code == 422 and "should match pattern" in r.text, bad
    spec = c.get("/openapi.json").json()["components"]["schemas"]["PromptRunIn"]["properties"]["source"]
    assert "captions|clip-retrieval|openverse|wikimedia" in str(spec)  # the registered names, as the schema says
    # a service whose own default mix is invalid: refused with the registry's answer
    bad_default = app_client(settings(tmp_path, prompt_source="laion"), launcher=rec)
    r = bad_default.post("/api/runs", json={"prompt": "chair"}, headers=AUTH)
    assert r.status_code == 422 and "valid names: captions, clip-retrieval, openverse, wikimedia" in r.text
    r = c.post("/api/runs", json={"prompt": "chair", "source": "wikimedia:200,openverse:100"}, headers=AUTH)
    assert r.status_code == 202 and rec.requests[-1].source == "wikimedia:200,openverse:100"
    r = c.post("/api/runs", json={"prompt": "chair"}, headers=AUTH)  # the service's SHAPEMINER_PROMPT_SOURCE
    assert r.status_code == 202 and rec.requests[-1].source is None


def test_each_image_credits_its_author_and_licence(client: TestClient, mined: Mined) -> None:
    factory = open_catalogue(mined.database_url)
    with factory() as s:
        pose = s.scalars(select(Pose).order_by(Pose.id)).first()
        assert pose is not None
        image_id, shape_id = pose.image_id, pose.shape_id
    try:
        with factory() as s, s.begin():
            im = s.get(Image, image_id)
            im.licence, im.attribution = "CC BY 4.0", '<a href="//commons.wikimedia.org/wiki/User:J">Jane &amp; Doe</a>'
        shape = client.get(f"/api/shapes/{shape_id}").json()
        mine = next(i for i in shape["images"] if i["image_id"] == image_id)
        assert (mine["licence"], mine["attribution"]) == ("CC BY 4.0", "Jane & Doe")  # markup dropped
        page = client.get(f"/shapes/{shape_id}").text
        assert '<span class="credit">CC BY 4.0 · Jane &amp; Doe</span>' in page  # escaped again by the page
        cl = client.get(shape["cluster"]["url"]).json()
        assert any(i["licence"] == "CC BY 4.0" and i["attribution"] == "Jane & Doe" for i in cl["images"])
    finally:
        with factory() as s, s.begin():
            im = s.get(Image, image_id)
            im.licence, im.attribution = None, None
