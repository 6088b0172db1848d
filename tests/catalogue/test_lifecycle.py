"""A run's lifecycle in the catalogue on SQLite and PostgreSQL: queued -> running (with stage progress and
heartbeats) -> succeeded / failed / crashed, the crash sweep against an explicit clock, and a rerun."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta

import pytest
from pydantic import ValidationError
from sqlalchemy import select

from miner_core.catalogue.db import make_engine, open_catalogue, upgrade
from miner_core.catalogue.lifecycle import (
    Heartbeat,
    RunTracker,
    aware,
    finish_run,
    heartbeat,
    queue_run,
    queued_flow_runs,
    record_failure,
    start_run,
    sweep_crashed,
)
from miner_core.catalogue.models import Run
from miner_core.catalogue.queries import run_header
from miner_core.errors import InputError
from miner_core.settings import Settings
from tests.catalogue.test_catalogue import db_url  # noqa: F401  (the sqlite / postgres fixture)

T0 = datetime(2026, 12, 15, 12, 0, 0, tzinfo=UTC)


def _factory(url: str):  # type: ignore[no-untyped-def]
    if not url.startswith("sqlite"):
        upgrade(make_engine(url))
    return open_catalogue(url)


def _run(factory, name: str) -> Run:  # type: ignore[no-untyped-def]
    with factory() as s:
        run = s.scalars(select(Run).where(Run.name == name)).one()
        s.expunge(run)
        return run


class Clock:
    """A settable clock for the tracker (stage seconds are differences of its readings)."""

    def __init__(self, t: datetime) -> None:
        self.t = t

    def __call__(self) -> datetime:
        return self.t


def test_start_progress_and_finish_record_real_times(db_url: str) -> None:  # noqa: F811
    factory = _factory(db_url)
    start_run(factory, "r1", "folder", source="/data/r1", flow_run_id="fr-1", now=T0)
    clock = Clock(T0)
    track = RunTracker(factory, "r1", clock)
    track.begin("masks", total=40)
    clock.t = T0 + timedelta(seconds=3)
    track.advance("masks", 25)
    run = _run(factory, "r1")
    assert (run.status, run.stage, run.attempts, run.flow_run_id) == ("running", "masks", 1, "fr-1")
    assert run.stages["masks"]["done"] == 25 and run.stages["masks"]["total"] == 40
    assert run.stages["masks"]["seconds"] is None and run.stages["masks"]["ended_at"] is None  # still running
    clock.t = T0 + timedelta(seconds=8)
    track.end("masks", done=38, refused=2)
    clock.t = T0 + timedelta(seconds=9)
    track.begin("reconstruct", total=3, unit="clusters")
    clock.t = T0 + timedelta(seconds=69)
    track.end("reconstruct", done=3, clusters={"0": {"seconds": 20.0, "device": "cpu", "ok": True}})
    finish_run(factory, "r1", now=T0 + timedelta(seconds=70))
    run = _run(factory, "r1")
    assert run.status == "succeeded" and run.stage == "reconstruct"
    assert run.stages["masks"] == {"done": 38, "total": 40, "unit": "images", "started_at": T0.isoformat(),
                                   "ended_at": (T0 + timedelta(seconds=8)).isoformat(), "seconds": 8.0,
                                   "refused": 2}  # fmt: skip
    assert run.stages["reconstruct"]["seconds"] == 60.0
    h = run_header(run, now=T0 + timedelta(hours=5))
    assert h["duration_s"] == 70.0  # start to end, not to now
    assert [(st["stage"], st["rate"]) for st in h["stages"]] == [("masks", 38 / 8.0), ("reconstruct", 3 / 60.0)]
    with pytest.raises(InputError, match="stage"):
        track.begin("meshing")


def test_sweep_marks_only_silent_running_runs_crashed(db_url: str) -> None:  # noqa: F811
    factory = _factory(db_url)
    start_run(factory, "alive", "folder", now=T0)
    start_run(factory, "silent", "folder", now=T0)
    queue_run(factory, "waiting", "prompt", prompt="chair")  # a queued run has no flow yet: never swept
    start_run(factory, "done", "folder", now=T0)
    finish_run(factory, "done", now=T0 + timedelta(seconds=5))
    RunTracker(factory, "silent").begin("reconstruct", total=4, unit="clusters")
    heartbeat(factory, "alive", now=T0 + timedelta(seconds=60))
    heartbeat(factory, "silent", now=T0 + timedelta(seconds=10))
    # at T0 + 95 s with a 90 s timeout: the silent run's last beat (T0 + 10 s) is 85 s old, not yet
    assert sweep_crashed(factory, 90, now=T0 + timedelta(seconds=95)) == []
    assert sweep_crashed(factory, 90, now=T0 + timedelta(seconds=101)) == ["silent"]
    silent = _run(factory, "silent")
    assert silent.status == "crashed" and aware(silent.ended_at) == T0 + timedelta(seconds=10)  # its last beat
    assert silent.counts["failure"]["stage"] == "reconstruct"
    assert "no heartbeat for more than 90 s" in silent.counts["failure"]["reason"]
    assert {n: _run(factory, n).status for n in ("alive", "waiting", "done")} == {
        "alive": "running", "waiting": "queued", "done": "succeeded"}  # fmt: skip
    assert sweep_crashed(factory, 90, now=T0 + timedelta(seconds=102)) == []  # swept once


def test_a_late_beat_revives_a_run_swept_as_crashed_and_a_rerun_starts_afresh(db_url: str) -> None:  # noqa: F811
    factory = _factory(db_url)
    start_run(factory, "r", "prompt", prompt="mug", now=T0)
    assert sweep_crashed(factory, 30, now=T0 + timedelta(seconds=31)) == ["r"]
    assert heartbeat(factory, "r", now=T0 + timedelta(seconds=32))  # the process was only stalled
    r = _run(factory, "r")
    assert (r.status, r.ended_at) == ("running", None)
    record_failure(factory, "r", "group", "InputError: no image left")
    assert not heartbeat(factory, "r")  # a failed run is not revived
    start_run(factory, "r", "prompt", prompt="mug", now=T0 + timedelta(hours=1))
    r = _run(factory, "r")
    assert (r.status, r.attempts, r.stages, r.ended_at) == ("running", 2, {}, None)
    assert aware(r.started_at) == T0 + timedelta(hours=1) and "failure" not in r.counts


def test_queue_does_not_demote_a_run_whose_flow_already_started(db_url: str) -> None:  # noqa: F811
    factory = _factory(db_url)
    start_run(factory, "q", "prompt", prompt="chair", now=T0)
    queue_run(factory, "q", "prompt", prompt="chair", flow_run_id="abc")  # the launcher writes after the flow began
    r = _run(factory, "q")
    assert (r.status, r.flow_run_id) == ("running", "abc")


def test_queued_flow_runs_are_the_current_launchs(db_url: str) -> None:  # noqa: F811
    """A requeue replaces the flow run a run waits on, also by none (a command-line rerun of a run the API
    once launched): an earlier launch's flow run, long over, is no longer the run's."""
    factory = _factory(db_url)
    queue_run(factory, "api", "folder", flow_run_id="fr-1")
    queue_run(factory, "cli", "folder")
    queue_run(factory, "again", "folder", flow_run_id="fr-2")
    start_run(factory, "again", "folder", now=T0)
    finish_run(factory, "again", now=T0 + timedelta(seconds=5))
    assert queued_flow_runs(factory) == {"fr-1": "api"}
    queue_run(factory, "again", "folder")  # rerun from the command line
    assert _run(factory, "again").flow_run_id is None and queued_flow_runs(factory) == {"fr-1": "api"}
    queue_run(factory, "again", "folder", flow_run_id="fr-3")
    assert queued_flow_runs(factory) == {"fr-1": "api", "fr-3": "again"}


def test_heartbeat_thread_beats_while_the_block_runs(tmp_path) -> None:  # type: ignore[no-untyped-def]
    factory = _factory(f"sqlite:///{tmp_path}/c.db")
    start_run(factory, "hb", "folder", now=T0)
    with Heartbeat(factory, "hb", interval_s=0.1) as hb:
        time.sleep(0.65)
    beats = hb.beats
    assert 5 <= beats <= 8  # one on entry, then every 0.1 s
    last = aware(_run(factory, "hb").heartbeat_at)
    assert last is not None and last > T0
    time.sleep(0.3)
    assert hb.beats == beats  # stopped with the block
    with pytest.raises(InputError, match="heartbeat interval"):
        Heartbeat(factory, "hb", 0)


def test_progress_callback_is_throttled_and_always_writes_the_end(tmp_path) -> None:  # type: ignore[no-untyped-def]
    factory = _factory(f"sqlite:///{tmp_path}/c.db")
    start_run(factory, "cb", "folder")
    track = RunTracker(factory, "cb")
    track.begin("group", total=100)
    writes: list[int] = []
    real = track.advance
    track.advance = lambda stage, done, total=None: (writes.append(done), real(stage, done, total))  # type: ignore[method-assign]
    report = track.callback("group", min_interval_s=3600)
    for k in range(1, 101):
        report(k, 100)
    assert writes == [1, 100]  # the first, then nothing for an hour but the end
    assert _run(factory, "cb").stages["group"]["done"] == 100


def test_heartbeat_settings_keep_a_margin() -> None:
    assert Settings(heartbeat_s=15, heartbeat_timeout_s=90).heartbeat_timeout_s == 90
    with pytest.raises(ValidationError, match="at least twice"):
        Settings(heartbeat_s=15, heartbeat_timeout_s=20)
    st = Settings(prefect_ui_url="", scheduled_prompts=" chair, godzilla ,chair,")
    assert st.scheduled_prompt_list() == ["chair", "godzilla"]
    assert st.prefect_ui_base({"PREFECT_API_URL": "http://127.0.0.1:4200/api"}) == "http://127.0.0.1:4200"
    assert st.prefect_ui_base({"PREFECT_API_URL": "https://api.prefect.cloud/api/accounts/a/workspaces/w"}) is None
    assert Settings(prefect_ui_url="http://ui:4200/").prefect_ui_base({}) == "http://ui:4200"
