"""Operational health read from the catalogue: per-prompt state, trends over days, warnings, timing samples.

What the ops page shows and ``/metrics`` exports, computed from the rows themselves (the metrics equal the
catalogue at every scrape; nothing is counted in the service's memory):

* :func:`prompt_health` -- per prompt label: runs by status, the latest run's status and start, the
  acceptance ratio (accepted / shapes) of the latest succeeded run with shapes and the median of the
  previous :data:`HISTORY_RUNS` such runs (the baseline; None with fewer than :data:`MIN_HISTORY`), image rows
  by status, shapes, accepted shapes, usable images per prompt source. Labels are bounded: every scheduled
  prompt, plus the :data:`LABEL_LIMIT` prompts with most runs in the last :data:`WINDOW_DAYS` days; the other
  prompts are summed under ``other``; folder and URL-list runs are ``(folder)`` and ``(urls)``.
* :func:`warnings` -- a scheduled prompt that has not started a run for :data:`MISSED_AFTER_H` hours (or never
  did), and a prompt whose latest acceptance ratio fell below :data:`DROP_FACTOR` times its baseline.
* :func:`queued_warnings` -- a run queued for more than :data:`QUEUED_AFTER_H` hours whose flow has not
  started (no worker polls its deployment's pool, or every one is busy).
* :func:`prompt_trends` -- per prompt and UTC day over the window: runs, images, shapes, acceptance, median
  reprojection loss.
* :func:`timing_samples` -- the stage seconds, per-cluster reconstruction seconds (by device) and run
  durations (by status) of the runs started in the window: the histograms of ``/metrics``.
"""

from __future__ import annotations

import statistics
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue.lifecycle import RUN_STATUSES, aware
from miner_core.catalogue.models import Cluster, Image, Run, Shape, utcnow
from miner_core.catalogue.queries import shape_counts

LABEL_LIMIT = 20  # prompt labels besides the scheduled ones; the rest are "other"
WINDOW_DAYS = 30  # trends, label ranking and timing histograms look this far back
HISTORY_RUNS = 14  # previous succeeded runs with shapes that make a prompt's baseline
MIN_HISTORY = 3  # fewer previous runs: no baseline, no drop warning
DROP_FACTOR = 0.5  # latest acceptance ratio below this times the baseline: a drop
MISSED_AFTER_H = 26.0  # a scheduled (daily) prompt with no run started for this long: missed
QUEUED_AFTER_H = 1.0  # a run queued this long with its flow not started: no worker is taking it
OTHER = "other"


def run_label(source_kind: str, prompt: str | None) -> str:
    """The prompt label of a run before bounding: its prompt, else ``(folder)`` / ``(urls)``."""
    return prompt if source_kind == "prompt" and prompt else f"({source_kind})"


@dataclass
class PromptHealth:
    """One prompt label's state (module docstring); times are aware UTC datetimes."""

    prompt: str
    scheduled: bool = False
    runs: dict[str, int] = field(default_factory=dict)
    last_status: str | None = None
    last_started_at: datetime | None = None
    acceptance_ratio: float | None = None
    baseline: float | None = None
    history: int = 0
    images: dict[str, int] = field(default_factory=dict)
    shapes: int = 0
    accepted: int = 0
    acquired: dict[str, int] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["last_started_at"] = self.last_started_at.isoformat() if self.last_started_at else None
        return d


@dataclass(frozen=True)
class _RunRow:
    id: int
    label: str
    status: str
    started_at: datetime
    ended_at: datetime | None
    acquisition: dict[str, Any]
    stages: dict[str, Any]


def _runs(s: Session) -> list[_RunRow]:
    rows = s.execute(
        select(Run.id, Run.source_kind, Run.prompt, Run.status, Run.started_at, Run.ended_at, Run.counts, Run.stages)
    ).all()
    out = []
    for rid, kind, prompt, status, started, ended, counts, stages in rows:
        out.append(_RunRow(rid, run_label(kind, prompt), status, aware(started) or utcnow(), aware(ended),
                           dict((counts or {}).get("acquisition") or {}), dict(stages or {})))  # fmt: skip
    return out


def bounded_labels(runs: list[_RunRow], scheduled: list[str], now: datetime) -> dict[str, str]:
    """Raw label -> exported label: scheduled prompts and ``(folder)``/``(urls)`` keep theirs, then the
    :data:`LABEL_LIMIT` labels with most runs in the window (ties by name), every other label ``other``."""
    since = now - timedelta(days=WINDOW_DAYS)
    recent = Counter(r.label for r in runs if r.started_at >= since)
    keep = set(scheduled) | {lab for lab in recent if lab.startswith("(")}
    ranked = sorted((lab for lab in recent if lab not in keep), key=lambda lab: (-recent[lab], lab))
    keep |= set(ranked[:LABEL_LIMIT])
    return {r.label: (r.label if r.label in keep else OTHER) for r in runs} | {p: p for p in scheduled}


def prompt_health(
    factory: sessionmaker[Session], scheduled: list[str] | None = None, now: datetime | None = None
) -> list[PromptHealth]:
    """Every prompt label's :class:`PromptHealth`, sorted by label (module docstring)."""
    t = now or utcnow()
    scheduled = list(scheduled or [])
    with factory() as s:
        runs = _runs(s)
        shapes = shape_counts(s)
        images = s.execute(select(Image.run_id, Image.status, func.count()).group_by(Image.run_id, Image.status)).all()
    labels = bounded_labels(runs, scheduled, t)
    out: dict[str, PromptHealth] = {p: PromptHealth(p, scheduled=True) for p in scheduled}
    by_id = {r.id: r for r in runs}
    ratios: dict[str, list[tuple[datetime, float]]] = defaultdict(list)
    for r in sorted(runs, key=lambda r: (r.started_at, r.id)):  # oldest first: the last one seen is the latest
        h = out.setdefault(labels[r.label], PromptHealth(labels[r.label]))
        h.runs[r.status] = h.runs.get(r.status, 0) + 1
        h.last_status, h.last_started_at = r.status, r.started_at
        n, acc = shapes.get(r.id, (0, 0))
        h.shapes += n
        h.accepted += acc
        if r.status == "succeeded" and n:
            ratios[h.prompt].append((r.started_at, acc / n))
        for src, y in r.acquisition.items():
            ok = y.get("ok", 0) if isinstance(y, dict) else 0
            h.acquired[src] = h.acquired.get(src, 0) + (int(ok) if isinstance(ok, int | float) else 0)
    for rid, status, n in images:
        run = by_id.get(int(rid))
        if run is None:
            continue
        h = out[labels[run.label]]
        h.images[str(status)] = h.images.get(str(status), 0) + int(n)
    for label, seq in ratios.items():
        h = out[label]
        h.acceptance_ratio = seq[-1][1]
        prev = [v for _, v in seq[:-1]][-HISTORY_RUNS:]
        h.history = len(prev)
        h.baseline = statistics.median(prev) if len(prev) >= MIN_HISTORY else None
    return sorted(out.values(), key=lambda h: h.prompt)


@dataclass(frozen=True)
class OpsWarning:
    """A condition an operator should look at: ``kind`` (missed | never_ran | acceptance_drop | queued_long),
    the prompt label and a sentence."""

    kind: str
    prompt: str
    message: str


def warnings(health: list[PromptHealth], now: datetime | None = None) -> list[OpsWarning]:
    """The warnings of :func:`prompt_health`'s rows (module docstring)."""
    t = now or utcnow()
    out = []
    for h in health:
        if h.scheduled and h.last_started_at is None:
            out.append(OpsWarning("never_ran", h.prompt, f"scheduled prompt {h.prompt!r} has never run"))
        elif h.scheduled and h.last_started_at is not None:
            age_h = (t - h.last_started_at).total_seconds() / 3600
            if age_h > MISSED_AFTER_H:
                last = h.last_started_at.isoformat()[:16]
                msg = f"scheduled prompt {h.prompt!r} has not run for {age_h:.0f} h (last start {last}Z)"
                out.append(OpsWarning("missed", h.prompt, msg))
        if h.baseline is not None and h.acceptance_ratio is not None and h.acceptance_ratio < DROP_FACTOR * h.baseline:
            out.append(OpsWarning("acceptance_drop", h.prompt,
                                f"prompt {h.prompt!r}: acceptance {h.acceptance_ratio:.0%} in its latest run, against "
                                f"{h.baseline:.0%} over its previous {h.history} runs"))  # fmt: skip
    return out


def queued_warnings(factory: sessionmaker[Session], now: datetime | None = None) -> list[OpsWarning]:
    """A ``queued_long`` warning per run queued for more than :data:`QUEUED_AFTER_H` hours, oldest first. A
    queued run's flow run that is over fails the run (the service's reconciliation); one that waits on is
    still scheduled in Prefect, and only a worker on its pool starts it."""
    t = now or utcnow()
    with factory() as s:
        rows = s.execute(select(Run.name, Run.source_kind, Run.prompt, Run.started_at)
                         .where(Run.status == "queued").order_by(Run.started_at)).all()  # fmt: skip
    out = []
    for name, kind, prompt, queued_at in rows:
        started = aware(queued_at)
        if started is None:
            continue
        age_h = (t - started).total_seconds() / 3600
        if age_h > QUEUED_AFTER_H:
            msg = (f"run {name!r} has been queued for {age_h:.1f} h (since {started.isoformat()[:16]}Z) and "
                   "its flow has not started: is a worker polling its deployment's work pool?")  # fmt: skip
            out.append(OpsWarning("queued_long", run_label(kind, prompt), msg))
    return out


def prompt_trends(
    factory: sessionmaker[Session], days: int = WINDOW_DAYS, now: datetime | None = None
) -> list[dict[str, Any]]:
    """Per prompt label (unbounded: the page shows the table) and UTC day of the runs started in the last ``days``
    days, by prompt then day: runs, usable images, shapes, accepted, acceptance (accepted / shapes) and the
    median reprojection loss of the day's shapes."""
    t = now or utcnow()
    since = t - timedelta(days=days)
    with factory() as s:
        runs = [r for r in _runs(s) if r.started_at >= since]
        ids = [r.id for r in runs]
        losses = s.execute(
            select(Cluster.run_id, Shape.reprojection_loss, Shape.accepted)
            .join(Shape, Shape.cluster_id == Cluster.id)
            .where(Cluster.run_id.in_(ids))
        ).all()
        ok_images = dict(
            s.execute(select(Image.run_id, func.count()).where(Image.run_id.in_(ids), Image.status == "ok")
                      .group_by(Image.run_id)).tuples().all()
        )  # fmt: skip
    day_of = {r.id: (r.label, r.started_at.date().isoformat()) for r in runs}
    rows: dict[tuple[str, str], dict[str, Any]] = {}
    for r in runs:
        e = rows.setdefault(day_of[r.id], {"prompt": day_of[r.id][0], "day": day_of[r.id][1], "runs": 0, "images": 0,
                                           "shapes": 0, "accepted": 0, "_losses": []})  # fmt: skip
        e["runs"] += 1
        e["images"] += int(ok_images.get(r.id, 0))
    for rid, loss, acc in losses:
        e = rows[day_of[int(rid)]]
        e["shapes"] += 1
        e["accepted"] += int(bool(acc))
        e["_losses"].append(float(loss))
    out = []
    for e in rows.values():
        ls = e.pop("_losses")
        e["acceptance"] = e["accepted"] / e["shapes"] if e["shapes"] else None
        e["median_error"] = statistics.median(ls) if ls else None
        out.append(e)
    return sorted(out, key=lambda e: (e["prompt"], e["day"]))


@dataclass
class TimingSamples:
    """Seconds observed in the window: per stage, per cluster by device, per run by its final status."""

    stages: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    reconstruction: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))
    runs: dict[str, list[float]] = field(default_factory=lambda: defaultdict(list))


def timing_samples(
    factory: sessionmaker[Session], days: int = WINDOW_DAYS, now: datetime | None = None
) -> TimingSamples:
    """The :class:`TimingSamples` of the runs started in the last ``days`` days (``runs.stages`` and the runs'
    start and end; running runs give their finished stages, not a duration)."""
    t = now or utcnow()
    since = t - timedelta(days=days)
    out = TimingSamples()
    with factory() as s:
        runs = [r for r in _runs(s) if r.started_at >= since]
    for r in runs:
        for stage, e in r.stages.items():
            sec = e.get("seconds") if isinstance(e, dict) else None
            if isinstance(sec, int | float):
                out.stages[stage].append(float(sec))
            clusters = e.get("clusters") if isinstance(e, dict) else None
            for c in clusters.values() if isinstance(clusters, dict) else ():
                if isinstance(c, dict) and isinstance(c.get("seconds"), int | float):
                    out.reconstruction[str(c.get("device") or "unknown")].append(float(c["seconds"]))
        if r.ended_at is not None and r.status in RUN_STATUSES and r.status not in ("queued", "running"):
            out.runs[r.status].append(max(0.0, (r.ended_at - r.started_at).total_seconds()))
    return out
