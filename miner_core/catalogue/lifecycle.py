"""A run's lifecycle in the catalogue, from the first second: status, stage progress, heartbeat, end.

Statuses (``runs.status``):

* ``queued`` -- launched (``POST /api/runs``), its flow not started yet (a Prefect flow run waiting for a
  worker); never swept as crashed.
* ``running`` -- its flow started (:func:`start_run`). ``started_at`` is when the run was asked for: the
  flow's start, or the time it was queued (``shapeminer mine`` and ``POST /api/runs`` queue it first), so that
  a run's duration is the wall time its requester saw.
* ``succeeded`` -- filed (``ended_at`` the end of filing); ``failed`` -- a stage raised, with
  ``counts["failure"] = {"stage", "reason"}``; ``crashed`` -- its flow process died (below).

Progress: ``runs.stage`` is the stage in progress (or the last one), ``runs.stages`` holds per stage
``{"done", "total", "unit", "started_at", "ended_at", "seconds"}`` plus stage extras (the reconstruction's
seconds and device per cluster), written by :class:`RunTracker` as stages begin, advance and end.

Crash detection: the process that runs a run's flow beats every ``heartbeat_s`` seconds (:class:`Heartbeat`,
a daemon thread writing ``runs.heartbeat_at``). :func:`sweep_crashed` turns a ``running`` run whose last beat
is older than ``timeout_s`` into ``crashed`` (``ended_at`` = its last beat, the reason in
``counts["failure"]``). The service sweeps whenever runs are read (API, pages, ``/metrics``), so a
``kill -9`` of the flow shows as ``crashed`` within ``timeout_s`` plus the sweep interval. A beat from a
run marked crashed (the process was only stalled, e.g. the database was away) turns it back to running.
A rerun under the same name starts the run again (``attempts`` counts the starts).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from types import TracebackType
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue.filing import ensure_run
from miner_core.catalogue.models import Run, utcnow
from miner_core.errors import InputError

log = logging.getLogger(__name__)

RUN_STATUSES: tuple[str, ...] = ("queued", "running", "succeeded", "failed", "crashed")
FINISHED: frozenset[str] = frozenset({"succeeded", "failed", "crashed"})
# the stages of a mining run, in order (acquire only for prompt and URL-list runs)
STAGES: tuple[str, ...] = ("acquire", "masks", "group", "reconstruct", "file")


def aware(dt: datetime | None) -> datetime | None:
    """``dt`` as an aware UTC datetime (SQLite hands back naive datetimes; they were written in UTC)."""
    if dt is None:
        return None
    return dt if dt.tzinfo is not None else dt.replace(tzinfo=UTC)


def _iso(dt: datetime) -> str:
    return dt.astimezone(UTC).isoformat()


def _one(s: Session, name: str) -> Run:
    run = s.scalar(select(Run).where(Run.name == name))
    if run is None:
        raise InputError(f"run {name}", "no such run in the catalogue")
    return run


def queue_run(
    factory: sessionmaker[Session],
    name: str,
    source_kind: str,
    prompt: str | None = None,
    source: str | None = None,
    flow_run_id: str | None = None,
) -> int:
    """Record run ``name`` as ``queued`` (launched, its flow not started): visible at once, never swept. A run
    whose flow already started (``running``: it may start before the launcher writes this) is left running.
    ``flow_run_id`` replaces an earlier launch's, also with None (a command-line rerun of a run the API once
    launched waits on no flow run, and an old one that is over must not fail it)."""
    run_id = ensure_run(factory, name, source_kind, prompt=prompt, source=source)
    with factory() as s, s.begin():
        run = _one(s, name)
        if run.status != "running" or not run.attempts:  # new (created running, never started), or finished
            run.status, run.ended_at, run.started_at = "queued", None, utcnow()
            run.flow_run_id = flow_run_id
        else:
            run.flow_run_id = flow_run_id or run.flow_run_id
    return run_id


def start_run(
    factory: sessionmaker[Session],
    name: str,
    source_kind: str,
    prompt: str | None = None,
    source: str | None = None,
    settings: dict[str, Any] | None = None,
    versions: dict[str, Any] | None = None,
    flow_run_id: str | None = None,
    now: datetime | None = None,
) -> int:
    """Run ``name`` starts now (created when new): ``running``, ``heartbeat_at`` = now, no end, no stage progress
    yet, a previous failure cleared, ``attempts`` + 1. ``started_at`` = now, except for a ``queued`` run, which
    keeps the time it was asked for (its duration is what its requester waited). Returns the run's id."""
    run_id = ensure_run(factory, name, source_kind, prompt=prompt, source=source, settings=settings,
                        versions=versions)  # fmt: skip
    t = now or utcnow()
    with factory() as s, s.begin():
        run = _one(s, name)
        if run.status != "queued" or not run.started_at:
            run.started_at = t
        run.status, run.ended_at, run.heartbeat_at = "running", None, t
        run.stage, run.stages, run.attempts = None, {}, (run.attempts or 0) + 1
        run.flow_run_id = flow_run_id or run.flow_run_id
        if settings is not None:
            run.settings = settings
        run.counts = {k: v for k, v in (run.counts or {}).items() if k != "failure"}
    return run_id


def heartbeat(factory: sessionmaker[Session], name: str, now: datetime | None = None) -> bool:
    """One beat of run ``name``: ``heartbeat_at`` = now, and a run swept as ``crashed`` back to ``running``
    (its process is alive). False when the run is not running (finished, or unknown): the beats may stop."""
    t = now or utcnow()
    with factory() as s, s.begin():
        n = s.execute(
            update(Run)
            .where(Run.name == name, Run.status.in_(("running", "crashed")))
            .values(heartbeat_at=t, status="running", ended_at=None)
        ).rowcount  # type: ignore[attr-defined]
    return bool(n)


class Heartbeat:
    """Beats run ``name`` every ``interval_s`` seconds from a daemon thread while the ``with`` block runs
    (the first beat on entry). A beat that fails (the database away) is logged and retried at the next
    interval, never raised into the run."""

    def __init__(self, factory: sessionmaker[Session], name: str, interval_s: float) -> None:
        if interval_s <= 0:
            raise InputError("heartbeat interval", f"must be positive seconds, got {interval_s}")
        self.factory, self.name, self.interval_s = factory, name, interval_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"heartbeat-{name}", daemon=True)
        self.beats = 0

    def _beat(self) -> None:
        try:
            heartbeat(self.factory, self.name)
            self.beats += 1
        except Exception as e:  # the run must go on; the sweep decides from the beats that did land
            log.warning("heartbeat of run %s failed: %s", self.name, e)

    def _loop(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._beat()

    def __enter__(self) -> Heartbeat:
        self._beat()
        self._thread.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self._stop.set()
        self._thread.join(timeout=self.interval_s + 5)


class RunTracker:
    """Writes the stage progress of run ``name`` (``runs.stage``, ``runs.stages``; module docstring).

    Each call is one short transaction. :meth:`callback` gives a ``(done, total)`` progress function that
    writes at most once every ``min_interval_s`` (and always at the end), for loops over many images."""

    def __init__(self, factory: sessionmaker[Session], name: str, clock: Callable[[], datetime] = utcnow) -> None:
        self.factory, self.name, self.clock = factory, name, clock
        self.current: str | None = None  # the stage this tracker last wrote as in progress

    def _update(self, stage: str, change: Callable[[dict[str, Any], datetime], None], current: bool = True) -> None:
        if stage not in STAGES:
            raise InputError("stage", f"must be one of {', '.join(STAGES)}, got {stage!r}")
        t = self.clock()
        with self.factory() as s, s.begin():
            run = _one(s, self.name)
            stages = {k: dict(v) for k, v in (run.stages or {}).items()}
            entry = stages.setdefault(stage, {"done": 0, "total": None, "unit": None, "started_at": _iso(t),
                                              "ended_at": None, "seconds": None})  # fmt: skip
            change(entry, t)
            run.stages = stages  # a new dict: SQLAlchemy's JSON type sees assignments, not mutations
            if current:
                run.stage = stage
        if current:
            self.current = stage

    def begin(self, stage: str, total: int | None = None, unit: str = "images") -> None:
        """Stage ``stage`` starts now, with ``total`` items of ``unit`` to do when known."""

        def change(e: dict[str, Any], t: datetime) -> None:
            e.update(done=0, total=total, unit=unit, started_at=_iso(t), ended_at=None, seconds=None)

        self._update(stage, change)

    def advance(self, stage: str, done: int, total: int | None = None) -> None:
        """``done`` items of ``stage`` finished (of ``total``, when it became known)."""

        def change(e: dict[str, Any], t: datetime) -> None:
            e["done"] = int(done)
            if total is not None:
                e["total"] = int(total)

        self._update(stage, change)

    def end(self, stage: str, done: int | None = None, total: int | None = None, **extra: Any) -> None:
        """Stage ``stage`` ended now: its seconds from its start, its final counts and ``extra`` JSON."""

        def change(e: dict[str, Any], t: datetime) -> None:
            e["ended_at"] = _iso(t)
            e["seconds"] = max(0.0, (t - datetime.fromisoformat(e["started_at"])).total_seconds())
            if done is not None:
                e["done"] = int(done)
            if total is not None:
                e["total"] = int(total)
            e.update(extra)

        self._update(stage, change)

    def callback(self, stage: str, min_interval_s: float = 1.0) -> Callable[[int, int], None]:
        """A ``(done, total)`` progress function for ``stage``, throttled (module docstring); a failed write is
        logged, never raised into the work it reports on."""
        last = [-float("inf")]

        def report(done: int, total: int) -> None:
            now = time.monotonic()
            if done < total and now - last[0] < min_interval_s:
                return
            last[0] = now
            try:
                self.advance(stage, done, total)
            except Exception as e:
                log.warning("progress of run %s (%s) not recorded: %s", self.name, stage, e)

        return report


@contextlib.contextmanager
def running(
    factory: sessionmaker[Session],
    name: str,
    source_kind: str,
    heartbeat_s: float,
    prompt: str | None = None,
    source: str | None = None,
    settings: dict[str, Any] | None = None,
    versions: dict[str, Any] | None = None,
    flow_run_id: str | None = None,
    recorded: tuple[type[BaseException], ...] = (),
) -> Iterator[RunTracker]:
    """Run ``name`` while the ``with`` block runs: :func:`start_run`, a :class:`Heartbeat` every
    ``heartbeat_s`` seconds, and the block's exception recorded as ``failed`` at the stage in progress (its
    type and message) before it propagates -- except the ``recorded`` types, whose raiser recorded the
    failure itself. Yields the run's :class:`RunTracker`."""
    start_run(factory, name, source_kind, prompt=prompt, source=source, settings=settings, versions=versions,
              flow_run_id=flow_run_id)  # fmt: skip
    track = RunTracker(factory, name)
    with Heartbeat(factory, name, heartbeat_s):
        try:
            yield track
        except recorded:
            raise
        except BaseException as e:
            with contextlib.suppress(Exception):  # the block's own error is the one to raise
                record_failure(factory, name, track.current or "start", f"{type(e).__name__}: {e}"[:2000])
            raise


def queued_flow_runs(factory: sessionmaker[Session]) -> dict[str, str]:
    """The ``queued`` runs that wait on a Prefect flow run: flow run id -> run name."""
    with factory() as s:
        rows = s.execute(select(Run.flow_run_id, Run.name).where(Run.status == "queued", Run.flow_run_id.is_not(None)))
        return {str(fr): str(name) for fr, name in rows}


def fail_unfinished(
    factory: sessionmaker[Session], name: str, reason: str, statuses: tuple[str, ...] = ("queued",)
) -> bool:
    """Record run ``name`` ``failed`` with ``reason`` (at its stage, else ``start``) when its status is one of
    ``statuses`` -- a launcher whose process ended before the run itself did; True when it was."""
    with factory() as s, s.begin():
        run = s.scalar(select(Run).where(Run.name == name))
        if run is None or run.status not in statuses:
            return False
        run.status, run.ended_at = "failed", utcnow()
        run.counts = {**(run.counts or {}), "failure": {"stage": run.stage or "start", "reason": reason}}
    return True


def finish_run(factory: sessionmaker[Session], name: str, now: datetime | None = None) -> None:
    """Run ``name`` ``succeeded`` now."""
    with factory() as s, s.begin():
        run = _one(s, name)
        run.status, run.ended_at = "succeeded", now or utcnow()


def record_failure(
    factory: sessionmaker[Session], name: str, stage: str, reason: str, counts: dict[str, Any] | None = None
) -> None:
    """Run ``name`` ``failed`` now at ``stage`` with ``reason`` (kept in ``counts["failure"]`` with ``counts``)."""
    with factory() as s, s.begin():
        run = _one(s, name)
        run.status, run.ended_at = "failed", utcnow()
        run.stage = stage if stage in STAGES else run.stage
        run.counts = {**(run.counts or {}), **(counts or {}), "failure": {"stage": stage, "reason": reason}}


def sweep_crashed(factory: sessionmaker[Session], timeout_s: float, now: datetime | None = None) -> list[str]:
    """Mark ``crashed`` every ``running`` run whose last heartbeat (its start when it never beat) is older than
    ``timeout_s`` seconds; returns their names. Compared in Python on aware UTC times (SQLite keeps naive
    ones); only running runs are read, a handful."""
    t = now or utcnow()
    limit = t - timedelta(seconds=timeout_s)
    crashed = []
    with factory() as s, s.begin():
        for run in s.scalars(select(Run).where(Run.status == "running")):
            last = aware(run.heartbeat_at) or aware(run.started_at)
            if last is None or last >= limit:
                continue
            run.status, run.ended_at = "crashed", last
            reason = f"no heartbeat for more than {timeout_s:g} s (last at {_iso(last)[:19]}Z): the flow process died"
            run.counts = {**(run.counts or {}), "failure": {"stage": run.stage or "start", "reason": reason}}
            crashed.append(run.name)
    for n in crashed:
        log.warning("run %s crashed: no heartbeat for more than %g s", n, timeout_s)
    return crashed
