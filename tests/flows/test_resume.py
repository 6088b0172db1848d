"""Resume after a crash: ``kill -9`` a running ``shapeminer mine`` once some reconstruction has finished:
the catalogue shows the run ``crashed`` once its heartbeat has been silent for the timeout; rerun it with
the same ``--name``: it completes (``succeeded``, second attempt), the finished tasks come from Prefect's
cache (logged ``Cached``) while the interrupted ones are recomputed, the GPU slot the killed run held is
freed rather than waited for, and the catalogue equals that of a clean run, whose recorded duration is its
command's wall time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.models import Cluster, Image, Pose, Run, Shape
from miner_core.service.app import create_app
from miner_core.settings import Settings
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.conftest import prefect_cli

ROOT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 4.0


def _env(base: Path, prefect_home: Callable[[Path], Path]) -> dict[str, str]:
    return {
        **os.environ,
        "PREFECT_HOME": str(prefect_home(base / "prefect")),
        "SHAPEMINER_DATA_DIR": str(base / "data"),
        "SHAPEMINER_DATABASE_URL": f"sqlite:///{base}/catalogue.db",
        "SHAPEMINER_STORE_URL": f"file://{base}/store",
        "SHAPEMINER_BACKBONE": "silhouette",
        # a short heartbeat, so that the crash shows within seconds (the defaults: 15 s beats, 90 s timeout)
        "SHAPEMINER_HEARTBEAT_S": "1",
        "SHAPEMINER_HEARTBEAT_TIMEOUT_S": str(TIMEOUT_S),
    }


def _service_settings(env: dict[str, str], tmp_path: Path) -> Settings:
    """The catalogue service over the run's catalogue, with the run's heartbeat timeout."""
    return Settings(database_url=env["SHAPEMINER_DATABASE_URL"], store_url=env["SHAPEMINER_STORE_URL"],
                    data_dir=tmp_path / "service-data", prompt_source="captions", run_launcher="subprocess",
                    heartbeat_s=1, heartbeat_timeout_s=TIMEOUT_S)  # fmt: skip


def snapshot(database_url: str) -> dict[str, Any]:
    """The catalogue's content, without surrogate ids and timestamps: what two equal runs must share."""
    with open_catalogue(database_url)() as s:
        clusters = {c.id: c for c in s.scalars(select(Cluster))}
        images = list(s.scalars(select(Image)))
        sha = {im.id: im.sha256 for im in images}
        shapes = list(s.scalars(select(Shape)))
        return {
            "runs": sorted(
                (r.name, r.status, tuple(sorted(r.counts.items(), key=str))) for r in s.scalars(select(Run))
            ),
            "images": sorted(
                (im.sha256, Path(im.source).name, im.status, clusters[im.cluster_id].label if im.cluster_id else None)
                for im in images
            ),
            "clusters": sorted((c.label, c.size, round(c.threshold, 6)) for c in clusters.values()),
            "shapes": sorted(
                (
                    clusters[sh.cluster_id].label,
                    tuple(sorted(sh.mesh_keys.items())),
                    round(sh.reprojection_loss, 6),
                    sh.accepted,
                )
                for sh in shapes
            ),
            "poses": sorted(
                (sha[p.image_id], tuple(round(v, 5) for row in p.R for v in row)) for p in s.scalars(select(Pose))
            ),
        }


def _mine(env: dict[str, str], world: Path, log: Path) -> subprocess.Popen[bytes]:
    args = ["mine", "--folder", str(world / "images"), "--masks", str(world / "masks"), "--name", "resume",
            "--min-size", "4", "--iters", "60"]  # fmt: skip
    with log.open("wb") as f:
        return subprocess.Popen(
            [sys.executable, "-m", "flows.cli", *args], cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT,
            start_new_session=True,  # its own process group: the kill takes the ephemeral Prefect server too
        )  # fmt: skip


def _logged_at(log: str, needle: str, after: datetime, last: bool = False) -> datetime:
    """When Prefect logged the first (or ``last``) line holding ``needle`` (it writes HH:MM:SS.mmm, local time,
    truncated to the millisecond), as the first such time after ``after`` (within a day of it)."""
    lines = [line for line in log.splitlines() if needle in line]
    line = lines[-1 if last else 0]
    at = datetime.combine(after.date(), datetime.strptime(line[:12], "%H:%M:%S.%f").time(), tzinfo=after.tzinfo)
    # the clock may read a few ms before `after`; a log line hours "before" it was written after midnight
    return at + timedelta(days=1) if at < after - timedelta(hours=12) else at


def _finished(log: str, task: str, state: str) -> int:
    return sum(1 for line in log.splitlines() if f"Task run '{task}-" in line and f"Finished in state {state}" in line)


@pytest.mark.slow
def test_kill_9_then_rerun_resumes_from_the_cache(tmp_path: Path, prefect_home: Callable[[Path], Path]) -> None:
    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=2, views=6, size=64, seed=3), world)  # two clusters: one cached, one redone
    env = _env(tmp_path / "crash", prefect_home)
    # one reconstruction at a time, as on a one-GPU worker: the tag limit the deployments document
    prefect_cli("concurrency-limit", "create", "gpu", "1", env=env, timeout=120)

    p = _mine(env, world, tmp_path / "crash.log")
    deadline = time.monotonic() + 400
    # one reconstruction reported Completed (its result is persisted before its state is set): kill -9 the
    # whole process group mid-run
    while _finished((tmp_path / "crash.log").read_text(), "reconstruct_task", "Completed()") < 1:
        assert p.poll() is None, "the run ended before it could be killed:\n" + (tmp_path / "crash.log").read_text()
        assert time.monotonic() < deadline, "no reconstruction finished in time"
        time.sleep(0.1)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait(timeout=30)
    assert p.returncode == -signal.SIGKILL
    killed_at = time.monotonic()
    crash_log = (tmp_path / "crash.log").read_text()
    done_before = _finished(crash_log, "reconstruct_task", "Completed()")
    assert done_before >= 1 and "file_task" not in crash_log  # killed mid-way, before filing
    # the run as the service shows it: running (mid-reconstruction) until the heartbeat timeout, then crashed
    with TestClient(create_app(_service_settings(env, tmp_path))) as client:
        first = client.get("/api/runs/resume").json()
        assert first["status"] == "running" and first["stage"] == "reconstruct", first
        rec = next(st for st in first["stages"] if st["stage"] == "reconstruct")
        # killed mid-way (the flow records a finished cluster within a second of its task, so the kill, at
        # the task's log line, may come before the count moved)
        assert 0 <= rec["done"] < rec["total"] and rec["ended_at"] is None, rec
        while (run := client.get("/api/runs/resume").json())["status"] == "running":
            assert time.monotonic() - killed_at < TIMEOUT_S + 10, run
            time.sleep(0.25)
        crashed_after = time.monotonic() - killed_at
    assert run["status"] == "crashed" and run["failure"]["stage"] == "reconstruct", run
    assert crashed_after <= TIMEOUT_S + 3.5  # the timeout, plus a beat interval and the sweep interval

    # the kill may come while a reconstruction holds the gpu slot, whose lease died with the ephemeral server:
    # leave it so for certain (the database still counts it), and the rerun must free it rather than wait
    prefect_cli("global-concurrency-limit", "update", "tag:gpu", "--active-slots", "1", env=env, timeout=120)
    p = _mine(env, world, tmp_path / "resume.log")
    assert p.wait(timeout=600) == 0, (tmp_path / "resume.log").read_text()[-3000:]
    log = (tmp_path / "resume.log").read_text()
    assert "freed the concurrency slots a killed run left held: {'gpu': 1}" in log, log
    assert _finished(log, "masks_task", "Cached") == 1 and _finished(log, "group_task", "Cached") == 1, log
    cached = _finished(log, "reconstruct_task", "Cached")
    recomputed = _finished(log, "reconstruct_task", "Completed()")
    assert cached >= done_before and recomputed >= 1, log  # finished work reused, the interrupted work redone

    with TestClient(create_app(_service_settings(env, tmp_path))) as client:
        run = client.get("/api/runs/resume").json()
    assert (run["status"], run["attempts"], run["failure"]) == ("succeeded", 2, None), run
    assert [st["stage"] for st in run["stages"]] == ["masks", "group", "reconstruct", "file"]
    assert all(st["ended_at"] and st["seconds"] is not None for st in run["stages"]), run["stages"]

    clean_env = _env(tmp_path / "clean", prefect_home)
    t0 = datetime.now().astimezone()
    p = _mine(clean_env, world, tmp_path / "clean.log")
    assert p.wait(timeout=600) == 0, (tmp_path / "clean.log").read_text()[-3000:]
    t1 = datetime.now().astimezone()
    with TestClient(create_app(_service_settings(clean_env, tmp_path))) as client:
        run = client.get("/api/runs/resume").json()
    # queued at the command's start, before the ephemeral Prefect API comes up, and ended by the filing, once
    # every reconstruction had finished: the duration holds the API's start and every task
    log = (tmp_path / "clean.log").read_text()
    started, ended = (datetime.fromisoformat(run[k]) for k in ("started_at", "ended_at"))
    assert t0 <= started <= _logged_at(log, "Starting temporary server", t0), (t0, started)
    ms = timedelta(milliseconds=1)  # the log's resolution
    assert _logged_at(log, "Task run 'reconstruct_task-", t0, last=True) <= ended, ended
    assert ended <= _logged_at(log, "Task run 'file_task-", t0, last=True) + ms <= t1 + ms, (ended, t1)
    assert run["duration_s"] == pytest.approx((ended - started).total_seconds(), abs=1e-3)
    resumed, clean = snapshot(env["SHAPEMINER_DATABASE_URL"]), snapshot(clean_env["SHAPEMINER_DATABASE_URL"])
    assert len(resumed["shapes"]) == cached + recomputed >= 2
    assert resumed == clean  # same rows, no duplicates, same meshes (content keys) and poses
