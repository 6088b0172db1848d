"""How ``POST /api/runs`` starts a mining run, chosen by name (``SHAPEMINER_RUN_LAUNCHER``).

* ``prefect`` -- through the run's Prefect deployment over Prefect's REST API (``PREFECT_API_URL``, with
  ``PREFECT_API_KEY`` as a bearer token when set): the deployment is looked up by name
  (``mine-folder/mine-folder``, ``mine-prompt/mine-prompt-<prompt>``; see ``deploy/prefect.yaml``), then
  a flow run is created with the run's parameters. A worker of the deployment's pool runs it.
* ``subprocess`` -- no Prefect server: ``python -m flows.cli mine ...`` in the background on this machine
  (the flow then runs on an ephemeral Prefect API). The run's row is created at once with status
  ``running``; a watcher marks it ``failed`` when the process exits non-zero.
* ``auto`` -- ``prefect`` when ``PREFECT_API_URL`` is set, else ``subprocess``.

miner_core never imports Prefect: the first talks HTTP, the second starts a process.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Protocol

import httpx
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from miner_core.catalogue.filing import ensure_run
from miner_core.catalogue.models import Run, utcnow
from miner_core.errors import InputError, ShapeMinerError
from miner_core.registry import Registry
from miner_core.settings import Settings


class LaunchError(ShapeMinerError):
    """The run could not be started (Prefect unreachable or refusing, process not started)."""


class RunConflict(ShapeMinerError):
    """A run of that name is already running."""


@dataclass(frozen=True)
class RunRequest:
    """A run to start: from a folder (with masks or not) or a prompt; parameters of the mining flows."""

    name: str
    folder: str | None = None
    masks: str | None = None
    prompt: str | None = None
    source: str = "clip-retrieval"
    num_images: int = 200
    min_size: int = 5
    iters: int = 800
    deployment: str | None = None

    @property
    def kind(self) -> str:
        return "folder" if self.folder is not None else "prompt"


@dataclass(frozen=True)
class LaunchResult:
    """What was started: the run name, the launcher, and the Prefect flow run (id, name) when there is one."""

    name: str
    launcher: str
    status: str = "scheduled"
    flow_run_id: str | None = None
    flow_run_name: str | None = None


class Launcher(Protocol):
    name: str

    def launch(self, req: RunRequest) -> LaunchResult: ...


@dataclass
class LaunchContext:
    """What a launcher may use: the settings, the catalogue, the environment, an HTTP transport (tests)."""

    settings: Settings
    factory: sessionmaker[Session]
    environ: dict[str, str] = field(default_factory=lambda: dict(os.environ))
    transport: httpx.BaseTransport | None = None


LAUNCHERS: Registry[Callable[[LaunchContext], Launcher]] = Registry("run launcher")


def slug(text: str) -> str:
    """A deployment-name slug of a prompt: lower case, runs of other characters as ``-``."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def default_run_name(prompt: str) -> str:
    """The name of a prompt run started without one: ``<prompt slug>-<UTC date>`` (``chair-2026-12-14``; the
    slug keeps names safe as folder names, unlike the raw prompt)."""
    return f"{slug(prompt)[:150] or 'prompt'}-{datetime.now(UTC):%Y-%m-%d}"


def flow_parameters(req: RunRequest) -> dict[str, Any]:
    """The parameters of ``mine-folder`` / ``mine-prompt`` (flows/mining.py) for ``req``."""
    if req.folder is not None:
        return {"path": req.folder, "masks": req.masks, "name": req.name, "min_size": req.min_size, "iters": req.iters}
    return {"prompt": req.prompt, "source": req.source, "num_images": req.num_images, "name": req.name,
            "min_size": req.min_size, "iters": req.iters}  # fmt: skip


class PrefectLauncher:
    """Creates a flow run of the run's deployment through Prefect's REST API (module docstring)."""

    name = "prefect"

    def __init__(self, ctx: LaunchContext) -> None:
        api = ctx.environ.get("PREFECT_API_URL", "").rstrip("/")
        if not api:
            raise LaunchError("run launcher prefect: PREFECT_API_URL is not set")
        headers = {}
        if ctx.environ.get("PREFECT_API_KEY"):
            headers["Authorization"] = f"Bearer {ctx.environ['PREFECT_API_KEY']}"
        self.client = httpx.Client(base_url=api + "/", headers=headers, timeout=10.0, transport=ctx.transport)

    def deployment_name(self, req: RunRequest) -> str:
        if req.deployment:
            return req.deployment
        return (
            "mine-folder/mine-folder" if req.folder is not None else f"mine-prompt/mine-prompt-{slug(req.prompt or '')}"
        )

    def launch(self, req: RunRequest) -> LaunchResult:
        dep = self.deployment_name(req)
        try:
            r = self.client.get(f"deployments/name/{dep}")
            if r.status_code == 404:
                raise InputError("deployment", f"no Prefect deployment named {dep!r}")
            r.raise_for_status()
            dep_id = r.json()["id"]
            r = self.client.post(
                f"deployments/{dep_id}/create_flow_run",
                json={"parameters": flow_parameters(req), "tags": ["shapeminer-api"]},
            )
            r.raise_for_status()
            fr = r.json()
        except httpx.HTTPStatusError as e:
            raise LaunchError(f"Prefect API refused the run ({e.response.status_code})") from None
        except (httpx.HTTPError, KeyError, ValueError) as e:
            raise LaunchError(f"Prefect API unreachable or answered nonsense ({type(e).__name__})") from None
        return LaunchResult(req.name, self.name, "scheduled", str(fr.get("id")), fr.get("name"))


class SubprocessLauncher:
    """Runs ``python -m flows.cli mine ...`` in the background on this machine (module docstring)."""

    name = "subprocess"

    def __init__(self, ctx: LaunchContext) -> None:
        self.ctx = ctx
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self.lock = threading.Lock()

    def command(self, req: RunRequest) -> list[str]:
        args = [sys.executable, "-m", "flows.cli", "mine", "--name", req.name, "--min-size", str(req.min_size),
                "--iters", str(req.iters)]  # fmt: skip
        if req.folder is not None:
            args += ["--folder", req.folder] + (["--masks", req.masks] if req.masks else [])
        else:
            args += ["--prompt", str(req.prompt), "--source", req.source, "--num-images", str(req.num_images)]
        return args

    def environment(self) -> dict[str, str]:
        """The child's environment: this process's, with the app's catalogue, store and data folder, and
        without the API token (the flow needs none, and must not carry it into its parameters)."""
        st = self.ctx.settings
        env = {k: v for k, v in self.ctx.environ.items() if k != "SHAPEMINER_API_TOKEN"}
        env.update({"SHAPEMINER_DATABASE_URL": st.database_url, "SHAPEMINER_STORE_URL": st.store_url,
                    "SHAPEMINER_DATA_DIR": str(st.data_dir)})  # fmt: skip
        return env

    def launch(self, req: RunRequest) -> LaunchResult:
        if req.folder is not None and not Path(req.folder).is_dir():
            raise InputError("folder", "not a folder on the service's machine")
        if req.masks is not None and not Path(req.masks).is_dir():
            raise InputError("masks", "not a folder on the service's machine")
        with self.lock:
            proc = self.processes.get(req.name)
            if proc is not None and proc.poll() is None:
                raise RunConflict(f"run {req.name}: already running")
            ensure_run(self.ctx.factory, req.name, req.kind, prompt=req.prompt, source=req.folder)
            with self.ctx.factory() as s, s.begin():
                run = s.scalars(select(Run).where(Run.name == req.name)).one()
                run.status, run.ended_at = "running", None
            log_dir = Path(self.ctx.settings.data_dir) / "runs" / req.name
            log_dir.mkdir(parents=True, exist_ok=True)
            with open(log_dir / "launch.log", "ab") as log:
                try:
                    proc = subprocess.Popen(self.command(req), stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=self.environment())  # fmt: skip
                except OSError as e:
                    raise LaunchError(f"run {req.name}: the mining process did not start ({e.strerror})") from None
            self.processes[req.name] = proc
        threading.Thread(target=self._watch, args=(req.name, proc), daemon=True).start()
        return LaunchResult(req.name, self.name, "running")

    def _watch(self, name: str, proc: subprocess.Popen[bytes]) -> None:
        """Mark the run failed when its process exits non-zero without having ended the run itself."""
        if proc.wait() == 0:
            return
        with self.ctx.factory() as s, s.begin():
            run = s.scalars(select(Run).where(Run.name == name)).one_or_none()
            if run is not None and run.status == "running":
                run.status, run.ended_at = "failed", utcnow()

    def wait(self, name: str, timeout: float) -> int:
        """The exit code of the run's process, waiting up to ``timeout`` seconds (tests, shutdown)."""
        return self.processes[name].wait(timeout)


@LAUNCHERS.register("prefect")
def _prefect(ctx: LaunchContext) -> Launcher:
    return PrefectLauncher(ctx)


@LAUNCHERS.register("subprocess")
def _subprocess(ctx: LaunchContext) -> Launcher:
    return SubprocessLauncher(ctx)


def resolve_launcher(ctx: LaunchContext) -> Launcher:
    """The launcher named by ``settings.run_launcher`` (``auto``: prefect when PREFECT_API_URL is set)."""
    name = ctx.settings.run_launcher
    if name == "auto":
        name = "prefect" if ctx.environ.get("PREFECT_API_URL") else "subprocess"
    return LAUNCHERS.get(name)(ctx)
