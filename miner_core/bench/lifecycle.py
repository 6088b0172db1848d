"""Benchmark suite ``lifecycle``: a run as an operator watches it, on a held-out world.

1. ``shapeminer mine`` (the Prefect flow, in its own process) mines a world of seed 211 (no test or tuning
   uses it) while this process reads ``/api/runs/{name}`` every 0.5 s through the service app: the status and
   stage progress seen while it runs, and afterwards the recorded duration against the command's wall time.
2. The same world under another name, killed with ``kill -9`` (the whole process group) once a cluster is
   reconstructed: seconds from the kill until the API says ``crashed``, against the stated window (the
   heartbeat timeout plus one beat and the sweep interval); then the rerun: ``succeeded``, second attempt.

The command runs as a subprocess (``python -m flows.cli``): :mod:`miner_core` never imports Prefect.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

SEED = 211
ROOT = Path(__file__).resolve().parents[2]  # the repository


def _env(base: Path, heartbeat_s: float, timeout_s: float) -> dict[str, str]:
    (base / "prefect").mkdir(parents=True, exist_ok=True)
    return {**os.environ, "PREFECT_HOME": str(base / "prefect"), "SHAPEMINER_DATA_DIR": str(base / "data"),
            "SHAPEMINER_DATABASE_URL": f"sqlite:///{base}/catalogue.db", "SHAPEMINER_STORE_URL": f"file://{base}/store",
            "SHAPEMINER_BACKBONE": "silhouette", "SHAPEMINER_HEARTBEAT_S": str(heartbeat_s),
            "SHAPEMINER_HEARTBEAT_TIMEOUT_S": str(timeout_s)}  # fmt: skip


def _mine(env: dict[str, str], world: Path, name: str, log: Path) -> subprocess.Popen[bytes]:
    args = [sys.executable, "-m", "flows.cli", "mine", "--folder", str(world / "images"), "--masks",
            str(world / "masks"), "--name", name, "--min-size", "4", "--iters", "200"]  # fmt: skip
    with log.open("wb") as f:
        return subprocess.Popen(args, cwd=ROOT, env=env, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)


def _client(env: dict[str, str], heartbeat_s: float, timeout_s: float) -> Any:
    from fastapi.testclient import TestClient

    from miner_core.service.app import create_app
    from miner_core.settings import Settings

    st = Settings(database_url=env["SHAPEMINER_DATABASE_URL"], store_url=env["SHAPEMINER_STORE_URL"],
                  data_dir=Path(env["SHAPEMINER_DATA_DIR"]), prompt_source="captions", run_launcher="subprocess",
                  heartbeat_s=heartbeat_s, heartbeat_timeout_s=timeout_s)  # fmt: skip
    return TestClient(create_app(st))


def _state(run: dict[str, Any]) -> tuple[Any, ...]:
    stages = ((st["stage"], st["done"], st["ended_at"] is not None) for st in run["stages"])
    return (run["status"], run["stage"], *stages)


def _get(client: Any, name: str) -> dict[str, Any] | None:
    r = client.get(f"/api/runs/{name}", params={"skipped_limit": 1})
    return dict(r.json()) if r.status_code == 200 else None


def bench_lifecycle(heartbeat_s: float = 5.0, timeout_s: float = 30.0) -> dict[str, Any]:
    from miner_core.synthetic.world import SynthConfig, generate_world

    tmp = Path(tempfile.mkdtemp(prefix="shapeminer-lifecycle-"))
    world = tmp / "world"
    generate_world(SynthConfig(shapes=3, views=8, size=64, seed=SEED), world)
    env = _env(tmp / "run", heartbeat_s, timeout_s)

    # 1. a whole run, watched
    states: list[tuple[float, tuple[Any, ...]]] = []
    t0 = time.monotonic()
    proc = _mine(env, world, "held-out", tmp / "held-out.log")
    with _client(env, heartbeat_s, timeout_s) as client:
        while proc.poll() is None:
            run = _get(client, "held-out")
            if run is not None and (not states or states[-1][1] != _state(run)):
                states.append((round(time.monotonic() - t0, 2), _state(run)))
            time.sleep(0.5)
        wall = time.monotonic() - t0
        final = _get(client, "held-out")
    if proc.returncode != 0 or final is None:
        raise RuntimeError(f"the held-out run failed: see {tmp / 'held-out.log'}")
    running = [s for _, s in states if s[0] == "running"]
    progress_steps = len(set(running))

    # 2. killed mid-reconstruction, then rerun
    proc = _mine(env, world, "killed", tmp / "killed.log")
    with _client(env, heartbeat_s, timeout_s) as client:
        while True:
            run = _get(client, "killed")
            rec = next((st for st in (run or {}).get("stages", []) if st["stage"] == "reconstruct"), None)
            if rec is not None and rec["done"] >= 1 and rec["ended_at"] is None:
                break
            if proc.poll() is not None:
                raise RuntimeError(f"the run to kill ended first: see {tmp / 'killed.log'}")
            time.sleep(0.2)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        killed = time.monotonic()
        while (run := _get(client, "killed")) is not None and run["status"] == "running":
            time.sleep(0.5)
        to_crashed = time.monotonic() - killed
    assert run is not None
    crashed = dict(run)
    proc = _mine(env, world, "killed", tmp / "rerun.log")
    proc.wait(timeout=900)
    with _client(env, heartbeat_s, timeout_s) as client:
        rerun = _get(client, "killed") or {}

    window = timeout_s + heartbeat_s + 2.0
    summary = {
        "held_out_wall_s": round(wall, 2),
        "held_out_duration_s": round(float(final["duration_s"]), 2),
        "wall_minus_duration_s": round(wall - float(final["duration_s"]), 2),
        "progress_states_seen_running": progress_steps,
        "stages_timed": {st["stage"]: round(float(st["seconds"]), 2) for st in final["stages"]},
        "heartbeat_s": heartbeat_s,
        "heartbeat_timeout_s": timeout_s,
        "kill_to_crashed_s": round(to_crashed, 2),
        "stated_window_s": window,
        "crashed_status": crashed["status"],
        "crashed_stage": (crashed.get("failure") or {}).get("stage"),
        "rerun_status": rerun.get("status"),
        "rerun_attempts": rerun.get("attempts"),
    }
    return {
        "summary": summary,
        "targets": {"wall_minus_duration_s": "a few seconds", "kill_to_crashed_s": f"<= {window:g}",
                    "crashed_status": "crashed", "rerun_status": "succeeded"},
        "instances": [{"t_s": t, "state": " ".join(map(str, s))} for t, s in states],
        "world": {"seed": SEED, "shapes": 3, "views": 8, "size": 64},
    }
