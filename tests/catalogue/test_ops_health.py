"""Operational health from the catalogue (miner_core.catalogue.monitoring) on SQLite and PostgreSQL: the
per-prompt state, warnings, bounded labels and trends against hand-counted worlds, and /metrics equal to
the rows (counted here with plain SQL, not through the module)."""

from __future__ import annotations

import statistics
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from sqlalchemy import text

from miner_core.catalogue import monitoring
from miner_core.catalogue.db import make_engine, open_catalogue, upgrade
from miner_core.catalogue.lifecycle import heartbeat, start_run
from miner_core.catalogue.models import Cluster, Image, Run, Shape
from tests.catalogue.test_catalogue import db_url  # noqa: F401  (the sqlite / postgres fixture)

NOW = datetime.now(UTC).replace(microsecond=0)


def _factory(url: str):  # type: ignore[no-untyped-def]
    if not url.startswith("sqlite"):
        upgrade(make_engine(url))
    return open_catalogue(url)


def add_run(factory, name: str, prompt: str | None, status: str, days_ago: float, shapes: tuple[int, int] = (0, 0),
            images: tuple[int, int] = (3, 1), stages: dict[str, Any] | None = None,
            acquisition: dict[str, Any] | None = None, minutes: float = 10.0) -> None:  # type: ignore[no-untyped-def]  # fmt: skip
    """A run of ``prompt`` (None: a folder run) started ``days_ago`` days before NOW, with ``shapes`` = (shapes,
    accepted), ``images`` = (ok, skipped) and the given stage records."""
    started = NOW - timedelta(days=days_ago)
    start_run(factory, name, "prompt" if prompt else "folder", prompt=prompt, now=started)
    with factory() as s, s.begin():
        run = s.query(Run).filter_by(name=name).one()
        run.status = status
        run.ended_at = None if status in ("running", "queued") else started + timedelta(minutes=minutes)
        run.stages = stages or {}
        run.counts = {"acquisition": acquisition} if acquisition else {}
        for i in range(images[0] + images[1]):
            s.add(Image(run_id=run.id, source=f"https://ex.org/{name}/{i}.jpg", sha256=f"{name}-{i}",
                        status="ok" if i < images[0] else "skipped"))  # fmt: skip
        for label in range(shapes[0]):
            cl = Cluster(run_id=run.id, label=label, threshold=0.5, size=3)
            s.add(cl)
            s.flush()
            s.add(Shape(cluster_id=cl.id, reprojection_loss=0.1 * (label + 1), one_minus_iou=0.2,
                        accepted=label < shapes[1], field_backend="grid"))  # fmt: skip


def chair_world(factory) -> None:  # type: ignore[no-untyped-def]
    """chair: four daily succeeded runs (acceptance 3/4, 2/4, 4/4, then 1/4: a drop against the median 3/4),
    lamp: one failed run two days ago, a folder run, and a crashed vase run."""
    for day, acc in ((4, 3), (3, 2), (2, 4), (1, 1)):
        add_run(factory, f"chair-{day}", "chair", "succeeded", day + 0.01, shapes=(4, acc),
                acquisition={"wikimedia": {"ok": 5, "named": 6}, "openverse": {"ok": 2}})  # fmt: skip
    add_run(factory, "lamp-2", "lamp", "failed", 2)
    add_run(factory, "folder-1", None, "succeeded", 1, shapes=(2, 2))
    add_run(factory, "vase-0", "vase", "crashed", 0.1)


def test_prompt_health_and_warnings_against_a_hand_counted_world(db_url: str) -> None:  # noqa: F811
    factory = _factory(db_url)
    chair_world(factory)
    health = {h.prompt: h for h in monitoring.prompt_health(factory, ["chair", "godzilla"], now=NOW)}
    assert set(health) == {"chair", "godzilla", "lamp", "vase", "(folder)"}
    chair = health["chair"]
    assert chair.runs == {"succeeded": 4} and chair.last_status == "succeeded" and chair.scheduled
    assert chair.acceptance_ratio == 0.25 and chair.history == 3
    assert chair.baseline == statistics.median([0.75, 0.5, 1.0]) == 0.75
    assert (chair.shapes, chair.accepted) == (16, 10) and chair.images == {"ok": 12, "skipped": 4}
    assert chair.acquired == {"wikimedia": 20, "openverse": 8}
    assert health["godzilla"].last_status is None and health["godzilla"].runs == {}
    assert health["vase"].last_status == "crashed" and health["lamp"].last_status == "failed"
    assert health["(folder)"].acceptance_ratio == 1.0 and health["(folder)"].baseline is None
    kinds = {(w.kind, w.prompt) for w in monitoring.warnings(list(health.values()), now=NOW)}
    assert kinds == {("never_ran", "godzilla"), ("acceptance_drop", "chair")}
    # a day and a half later the daily chair schedule has missed its run (last start 1 day + 15 min ago)
    later = NOW + timedelta(hours=26)
    health2 = monitoring.prompt_health(factory, ["chair"], now=later)
    assert ("missed", "chair") in {(w.kind, w.prompt) for w in monitoring.warnings(health2, now=later)}


def test_a_run_queued_an_hour_without_a_worker_is_a_warning(db_url: str, tmp_path: Path) -> None:  # noqa: F811
    """Queued 90 minutes ago and still waiting: a warning naming the run and what to check; queued 20 minutes
    ago, or queued long ago but started since, none. The ops page lists it."""
    from miner_core.catalogue.lifecycle import queue_run

    factory = _factory(db_url)
    for name, minutes in (("lamps-a", 90), ("lamps-b", 20), ("lamps-c", 300)):
        queue_run(factory, name, "prompt", prompt="lamp", flow_run_id=f"fr-{name}")
        with factory() as s, s.begin():
            s.query(Run).filter_by(name=name).one().started_at = NOW - timedelta(minutes=minutes)
    start_run(factory, "lamps-c", "prompt", prompt="lamp", now=NOW)
    warned = monitoring.queued_warnings(factory, now=NOW)
    assert [(w.kind, w.prompt) for w in warned] == [("queued_long", "lamp")]
    assert warned[0].message.startswith("run 'lamps-a' has been queued for 1.5 h (since ")
    assert "is a worker polling its deployment's work pool?" in warned[0].message
    assert monitoring.queued_warnings(factory, now=NOW - timedelta(minutes=31)) == []  # 59 minutes then
    from miner_core.service.app import create_app
    from miner_core.settings import Settings

    st = Settings(database_url=db_url, store_url=f"file://{tmp_path}/store", data_dir=tmp_path / "data",
                  run_launcher="subprocess", prompt_source="captions")  # fmt: skip
    page = TestClient(create_app(st, factory=factory)).get("/ops").text
    assert 'class="warning queued_long"' in page and "run &#39;lamps-a&#39; has been queued for" in page


def test_prompt_labels_are_bounded(db_url: str) -> None:  # noqa: F811
    factory = _factory(db_url)
    for k in range(monitoring.LABEL_LIMIT + 5):  # prompt p00 has the most runs, p24 the fewest
        for r in range(1 + (monitoring.LABEL_LIMIT + 5 - k) // 5):
            add_run(factory, f"p{k:02d}-{r}", f"p{k:02d}", "succeeded", 1 + r, images=(1, 0))
    add_run(factory, "old", "ancient", "succeeded", monitoring.WINDOW_DAYS + 5, images=(1, 0))
    health = monitoring.prompt_health(factory, ["p24"], now=NOW)
    labels = {h.prompt for h in health}
    assert "p24" in labels  # scheduled: always its own label
    assert "ancient" not in labels and monitoring.OTHER in labels  # out of the window: folded into other
    assert len(labels) == monitoring.LABEL_LIMIT + 2  # the top 20, the scheduled one, other
    with factory() as s:
        total = s.execute(text("SELECT count(*) FROM runs")).scalar_one()
    assert sum(sum(h.runs.values()) for h in health) == total  # nothing lost in the folding


def test_trends_per_prompt_and_day(db_url: str) -> None:  # noqa: F811
    factory = _factory(db_url)
    chair_world(factory)
    add_run(factory, "chair-1b", "chair", "failed", 1.02)
    rows = {(t["prompt"], t["day"]): t for t in monitoring.prompt_trends(factory, now=NOW)}
    day1 = (NOW - timedelta(days=1.01)).date().isoformat()
    t = rows[("chair", day1)]
    assert (t["runs"], t["images"], t["shapes"], t["accepted"]) == (2, 6, 4, 1)
    assert t["acceptance"] == 0.25 and abs(t["median_error"] - 0.25) < 1e-12  # losses .1 .2 .3 .4


def test_timing_samples_and_metrics_equal_the_rows(db_url: str, tmp_path: Path) -> None:  # noqa: F811
    from miner_core.service.app import create_app
    from miner_core.settings import Settings

    factory = _factory(db_url)
    chair_world(factory)
    stage = {"done": 4, "seconds": 12.5, "started_at": NOW.isoformat()}
    rec = {**stage, "seconds": 61.0, "clusters": {"0": {"seconds": 30.0, "device": "cpu", "ok": True},
                                                  "1": {"seconds": 31.0, "device": "cuda", "ok": False}}}  # fmt: skip
    add_run(factory, "mug-0", "mug", "running", 0.01, stages={"masks": stage, "reconstruct": rec})
    heartbeat(factory, "mug-0")  # alive: the scrape's crash sweep leaves it running
    samples = monitoring.timing_samples(factory, now=NOW)
    assert samples.stages["masks"] == [12.5] and samples.reconstruction == {"cpu": [30.0], "cuda": [31.0]}
    assert sorted(samples.runs) == ["crashed", "failed", "succeeded"] and len(samples.runs["succeeded"]) == 5
    st = Settings(database_url=db_url, store_url=f"file://{tmp_path}/store", data_dir=tmp_path / "data",
                  run_launcher="subprocess", prompt_source="captions", scheduled_prompts="chair,godzilla")  # fmt: skip
    with TestClient(create_app(st, factory=factory)) as client:
        body = client.get("/metrics").text
    fams = {f.name: f for f in text_string_to_metric_families(body)}

    def value(name: str, **labels: str) -> float:
        got = [s.value for s in fams[name].samples if s.name == name and s.labels == labels]
        assert len(got) == 1, (name, labels, got)
        return got[0]

    with factory() as s:  # the figures, counted with plain SQL
        by_status = dict(s.execute(text("SELECT status, count(*) FROM runs GROUP BY status")).all())
        chair_runs = s.execute(text("SELECT count(*) FROM runs WHERE prompt = 'chair'")).scalar_one()
        chair_ok = s.execute(text("SELECT count(*) FROM images i JOIN runs r ON i.run_id = r.id "
                                  "WHERE r.prompt = 'chair' AND i.status = 'ok'")).scalar_one()  # fmt: skip
        shapes = s.execute(text("SELECT count(*) FROM shapes")).scalar_one()
        q = "SELECT count(*) FROM shapes sh JOIN clusters c ON sh.cluster_id = c.id JOIN runs r ON c.run_id = r.id"
        chair_shapes = s.execute(text(q + " WHERE r.prompt = 'chair'")).scalar_one()
        latest = s.execute(text("SELECT started_at FROM runs WHERE prompt = 'chair' ORDER BY started_at DESC")).first()
    for status in ("running", "succeeded", "failed", "crashed", "queued"):
        assert value("shapeminer_runs", status=status) == by_status.get(status, 0)
    assert value("shapeminer_runs_in_flight") == by_status.get("running", 0) + by_status.get("queued", 0) == 1
    assert value("shapeminer_prompt_runs", prompt="chair", status="succeeded") == chair_runs == 4
    assert value("shapeminer_prompt_images", prompt="chair", status="ok") == chair_ok == 12
    assert value("shapeminer_shapes") == shapes and value("shapeminer_prompt_shapes", prompt="chair") == chair_shapes
    started = datetime.fromisoformat(latest[0]) if isinstance(latest[0], str) else latest[0]  # SQLite: text
    started = started if started.tzinfo else started.replace(tzinfo=UTC)
    assert value("shapeminer_prompt_last_run_start_timestamp_seconds", prompt="chair") == started.timestamp()
    assert value("shapeminer_prompt_last_run", prompt="vase", status="crashed") == 1
    assert value("shapeminer_prompt_last_run", prompt="vase", status="succeeded") == 0
    assert value("shapeminer_prompt_scheduled", prompt="godzilla") == 1
    # never ran: no start time (the never-ran alert keys on its absence)
    starts = fams["shapeminer_prompt_last_run_start_timestamp_seconds"].samples
    assert not [x for x in starts if x.labels["prompt"] == "godzilla"]
    assert value("shapeminer_prompt_acceptance_ratio", prompt="chair") == 0.25
    assert value("shapeminer_prompt_acceptance_ratio_baseline", prompt="chair") == 0.75
    assert value("shapeminer_acquired_images", prompt="chair", source="wikimedia") == 20
    def hist(name: str) -> dict[tuple[str, tuple[tuple[str, str], ...]], float]:
        return {(x.name, tuple(sorted(x.labels.items()))): x.value for x in fams[name].samples}

    rec_h = hist("shapeminer_reconstruction_seconds")
    assert rec_h[("shapeminer_reconstruction_seconds_bucket", (("device", "cpu"), ("le", "20")))] == 0
    assert rec_h[("shapeminer_reconstruction_seconds_bucket", (("device", "cpu"), ("le", "30")))] == 1
    assert rec_h[("shapeminer_reconstruction_seconds_bucket", (("device", "cuda"), ("le", "+Inf")))] == 1
    assert rec_h[("shapeminer_reconstruction_seconds_sum", (("device", "cuda"),))] == 31.0
    run_h = hist("shapeminer_run_duration_seconds")
    assert run_h[("shapeminer_run_duration_seconds_count", (("status", "succeeded"),))] == 5
    assert run_h[("shapeminer_run_duration_seconds_sum", (("status", "succeeded"),))] == 5 * 600.0
