"""How ``POST /api/runs`` starts a mining run, chosen by name (``SHAPEMINER_RUN_LAUNCHER``).

* ``prefect`` -- through the run's Prefect deployment over Prefect's REST API (``PREFECT_API_URL``, with
  ``PREFECT_API_KEY`` as a bearer token when set): the deployment is looked up by name
  (``mine-folder/mine-folder``, ``mine-prompt/mine-prompt-<prompt>``, else the on-demand
  ``mine-prompt/mine-prompt``; see ``deploy/prefect.yaml``), then
  a flow run is created with the run's parameters and named after the run. A worker of the deployment's
  pool runs it. A run still ``queued`` when its flow run is over (cancelled, crashed before its flow began,
  or completed while filing into another catalogue) is recorded ``failed`` with why
  (:meth:`PrefectLauncher.reconcile`, called by the service's sweep). An answer that says "busy, try
  again" (429, 503: a SQLite-backed server answers 503 while its scheduler holds the database) is
  retried briefly, as Prefect's own client retries it (:meth:`PrefectLauncher.request`).
* ``subprocess`` -- no Prefect server: ``python -m flows.cli mine ...`` in the background on this machine
  (the flow then runs on an ephemeral Prefect API). The run's row is created at once with status
  ``queued`` (``running`` once its flow starts); a watcher marks it ``failed`` when the process exits non-zero.
* ``auto`` -- ``prefect`` when ``PREFECT_API_URL`` is set, else ``subprocess``.

Limits of ``POST /api/runs`` (the API checks them before a launcher is called): a folder (and a masks
folder) must resolve, symlinks followed, inside one of ``SHAPEMINER_RUN_ROOTS`` (:func:`confine_folder`;
the launcher gets the resolved path), and at most ``SHAPEMINER_API_MAX_RUNS`` runs started through the
API may be in progress at once (:meth:`Launcher.in_progress`).

miner_core never imports Prefect: the first talks HTTP, the second starts a process.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import httpx
from sqlalchemy.orm import Session, sessionmaker

from miner_core.acquire.retry import Clock, Retrier, RetryGiveUp, RetryPolicy
from miner_core.catalogue.lifecycle import fail_unfinished, queue_run, queued_flow_runs
from miner_core.errors import InputError, ShapeMinerError
from miner_core.pipeline.run_names import run_dir, slug
from miner_core.registry import Registry
from miner_core.settings import Settings

log = logging.getLogger(__name__)


class LaunchError(ShapeMinerError):
    """The run could not be started (Prefect unreachable or refusing, process not started)."""


class RunConflict(ShapeMinerError):
    """A run of that name is already running."""


class FolderRefused(ShapeMinerError):
    """A folder run's folder is not inside the run roots (``SHAPEMINER_RUN_ROOTS``), or none are configured.
    The message names the setting and the request field, never a server path."""


RUN_ROOTS_VAR = "SHAPEMINER_RUN_ROOTS"


def run_root_list(settings: Settings) -> list[Path]:
    """The configured run roots (``settings.run_roots``, comma-separated), each resolved (symlinks followed);
    empty when none are set."""
    return [Path(r.strip()).expanduser().resolve() for r in settings.run_roots.split(",") if r.strip()]


def confine_folder(roots: list[Path], folder: str, field_name: str = "folder") -> str:
    """``folder`` resolved (``Path.resolve(strict=True)``: symlinks followed, ``..`` collapsed) when that is
    an existing folder equal to or below one of ``roots``; else :class:`FolderRefused`.

    The same refusal answers a path outside the roots whether or not it exists (no probing of the server's
    file system); a path inside a root that is missing or not a folder raises :class:`InputError` instead."""
    if not roots:
        raise FolderRefused(f"{field_name}: folder runs through the API are disabled ({RUN_ROOTS_VAR} is empty)")
    refused = FolderRefused(f"{field_name}: not inside a folder {RUN_ROOTS_VAR} allows")
    path = Path(folder)
    if not path.is_absolute():  # relative to the service's working folder: never meant
        raise refused
    try:
        target = path.resolve(strict=False)  # the symlinks that exist are followed already
    except (OSError, RuntimeError):
        raise refused from None
    if not any(target.is_relative_to(r) for r in roots):
        raise refused
    try:
        resolved = path.resolve(strict=True)
    except (OSError, RuntimeError):
        raise InputError(field_name, "no such folder under the run roots") from None
    if not any(resolved.is_relative_to(r) for r in roots):
        raise refused
    if not resolved.is_dir():
        raise InputError(field_name, "not a folder")
    return str(resolved)


@dataclass(frozen=True)
class RunRequest:
    """A run to start: from a folder (with masks or not) or a prompt; parameters of the mining flows."""

    name: str
    folder: str | None = None
    masks: str | None = None
    prompt: str | None = None
    source: str | None = None  # a prompt source or mix; None: the flow's SHAPEMINER_PROMPT_SOURCE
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

    def in_progress(self) -> int:
        """How many runs this launcher started are not finished yet (the API's concurrency cap)."""
        ...

    def reconcile(self) -> list[str]:
        """Record failed the ``queued`` runs whose launch ended without starting them; their names."""
        ...


@dataclass
class LaunchContext:
    """What a launcher may use: the settings, the catalogue, the environment, an HTTP transport (tests)."""

    settings: Settings
    factory: sessionmaker[Session]
    environ: dict[str, str] = field(default_factory=lambda: dict(os.environ))
    transport: httpx.BaseTransport | None = None


LAUNCHERS: Registry[Callable[[LaunchContext], Launcher]] = Registry("run launcher")
API_TAG = "shapeminer-api"  # the tag of every Prefect flow run this API creates
ACTIVE_STATES = ("SCHEDULED", "PENDING", "RUNNING", "PAUSED", "CANCELLING")  # Prefect state types not final
FINAL_STATES = ("COMPLETED", "FAILED", "CRASHED", "CANCELLED")  # Prefect's final state types
PROMPT_ON_DEMAND = "mine-prompt"  # the deployment of a prompt run with no deployment of its own
RECONCILE_BATCH = 200  # queued runs looked up in Prefect per reconciliation (the oldest wait longest anyway)


PREFECT_RETRY = RetryPolicy(attempts=4, backoff=0.25, max_retry_after=5.0, deadline=5.0)
"""How the launcher retries a busy Prefect API: waits of 0.25, 0.5 and 1 s (or its ``Retry-After``, up to 5 s),
never past 5 s in all, so that ``POST /api/runs`` still answers within seconds when Prefect stays busy."""
PREFECT_BUSY = (429, 503)
"""The answers that say the request was not processed: Too Many Requests, and Prefect's Service Unavailable (its
transaction rolled back). A 502 is not among them: a gateway may have passed the request on, and a flow run
created twice would mine the run twice."""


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
        self.factory = ctx.factory
        self.clock: Clock | None = None  # the retries' clock (tests inject one that does not sleep)

    def request(self, method: str, path: str, retry: bool = True, **kwargs: Any) -> httpx.Response:
        """``method`` ``path`` on the Prefect API, sent again while the answer is one of :data:`PREFECT_BUSY`,
        under :data:`PREFECT_RETRY` (once only without ``retry``); the last answer once it gives up. Other answers
        and transport errors (Prefect down) come back at once."""
        retrier = Retrier(PREFECT_RETRY if retry else RetryPolicy(attempts=1), self.clock)
        for attempt in retrier.attempts:
            r = self.client.request(method, path, **kwargs)
            if r.status_code not in PREFECT_BUSY:
                break
            try:
                retrier.wait(attempt, url=str(r.request.url), problem=f"HTTP {r.status_code}", status=r.status_code,
                             retry_after_header=r.headers.get("Retry-After"))  # fmt: skip
            except RetryGiveUp:
                break
        return r

    def in_progress(self) -> int:
        """Flow runs tagged ``shapeminer-api`` (those this API created, by any worker or earlier process of
        the service) that Prefect holds as scheduled, pending, running, paused or cancelling: Prefect's own
        count (``POST /flow_runs/count``), so the cap holds across service processes and restarts. A run
        queued but not yet picked up by a worker counts too. LaunchError when Prefect does not answer."""
        body = {"flow_runs": {"tags": {"all_": [API_TAG]}, "state": {"type": {"any_": list(ACTIVE_STATES)}}}}
        try:
            r = self.request("POST", "flow_runs/count", json=body)
            r.raise_for_status()
            return int(r.json())
        except httpx.HTTPStatusError as e:
            raise LaunchError(f"Prefect API refused to count the runs ({e.response.status_code})") from None
        except (httpx.HTTPError, ValueError, TypeError) as e:
            raise LaunchError(f"Prefect API unreachable or answered nonsense ({type(e).__name__})") from None

    def reconcile(self) -> list[str]:
        """Record ``failed`` each ``queued`` run whose Prefect flow run is over (or gone) although the run never
        started in this catalogue, with why: a flow run cancelled or crashed before its flow began (a pull
        step, the worker's infrastructure), one that failed before filing anything (its parameters), or one
        that completed while filing into another catalogue (a worker with another ``SHAPEMINER_DATABASE_URL``,
        or a relative ``SHAPEMINER_DATA_DIR`` in another working directory). Without it such a run would stay
        ``queued`` on the ops page for ever. A flow run starts its run before it can end, so a run still
        ``queued`` when Prefect holds its flow run final never will start. LaunchError when Prefect does not
        answer; the names of the runs failed."""
        queued = dict(list(queued_flow_runs(self.factory).items())[:RECONCILE_BATCH])
        if not queued:
            return []
        body = {"flow_runs": {"id": {"any_": list(queued)}}, "limit": len(queued)}
        try:
            # not retried: the sweep that calls it runs inside a read of the runs, and runs again in 30 s
            r = self.request("POST", "flow_runs/filter", retry=False, json=body)
            r.raise_for_status()
            found = {str(fr["id"]): fr for fr in r.json()}
        except httpx.HTTPStatusError as e:
            raise LaunchError(f"Prefect API refused to list the flow runs ({e.response.status_code})") from None
        except (httpx.HTTPError, KeyError, ValueError, TypeError) as e:
            raise LaunchError(f"Prefect API unreachable or answered nonsense ({type(e).__name__})") from None
        failed = []
        for fr_id, name in queued.items():
            reason = ended_unstarted(fr_id, found.get(fr_id))
            if reason and fail_unfinished(self.factory, name, reason):
                log.warning("run %s: %s", name, reason)
                failed.append(name)
        return failed

    def deployment_names(self, req: RunRequest) -> list[str]:
        """The deployments to run ``req`` by, the first that exists: the one asked for; else a folder's
        ``mine-folder``; else a prompt's own (``mine-prompt-<prompt>``, the scheduled ones of
        ``deploy/prefect.yaml``, with their source quotas) and then the on-demand ``mine-prompt`` for any
        other prompt."""
        if req.deployment:
            return [req.deployment]
        if req.folder is not None:
            return ["mine-folder/mine-folder"]
        return [f"mine-prompt/mine-prompt-{slug(req.prompt or '')}", f"mine-prompt/{PROMPT_ON_DEMAND}"]

    def deployment_id(self, names: list[str]) -> str:
        """The id of the first of ``names`` Prefect has; InputError naming them all when it has none."""
        for dep in names:
            r = self.request("GET", f"deployments/name/{dep}")
            if r.status_code == 404:
                continue
            r.raise_for_status()
            return str(r.json()["id"])
        raise InputError("deployment", "no Prefect deployment named " + " or ".join(repr(d) for d in names))

    def launch(self, req: RunRequest) -> LaunchResult:
        try:
            dep_id = self.deployment_id(self.deployment_names(req))
            r = self.request(
                "POST",
                f"deployments/{dep_id}/create_flow_run",
                json={"name": req.name, "parameters": flow_parameters(req), "tags": [API_TAG]},
            )
            r.raise_for_status()
            fr = r.json()
        except httpx.HTTPStatusError as e:
            raise LaunchError(f"Prefect API refused the run ({e.response.status_code})") from None
        except (httpx.HTTPError, KeyError, ValueError) as e:
            raise LaunchError(f"Prefect API unreachable or answered nonsense ({type(e).__name__})") from None
        queue_run(self.factory, req.name, req.kind, prompt=req.prompt, source=req.folder, flow_run_id=str(fr.get("id")))
        return LaunchResult(req.name, self.name, "scheduled", str(fr.get("id")), fr.get("name"))


def ended_unstarted(flow_run_id: str, flow_run: dict[str, Any] | None) -> str | None:
    """Why a queued run's Prefect flow run (as ``POST /flow_runs/filter`` lists it; None: not there) will never
    start the run in this catalogue, or None while it still may."""
    if flow_run is None:
        return f"its Prefect flow run {flow_run_id} no longer exists (deleted before it started the run)"
    state = flow_run.get("state") or {}
    kind = str(state.get("type") or "")
    if kind not in FINAL_STATES:
        return None
    name = flow_run.get("name") or flow_run_id
    if kind == "COMPLETED":
        return (f"its Prefect flow run {name} completed without starting the run in this catalogue: the worker "
                "files into another one (give it this service's SHAPEMINER_DATABASE_URL and SHAPEMINER_STORE_URL, "
                "or the same absolute SHAPEMINER_DATA_DIR)")  # fmt: skip
    message = str(state.get("message") or "").strip()[:1000]
    return f"its Prefect flow run {name} ended {kind} before the run started" + (f": {message}" if message else "")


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
            args += ["--prompt", str(req.prompt), "--num-images", str(req.num_images)]
            args += ["--source", req.source] if req.source else []
        return args

    def in_progress(self) -> int:
        """Mining processes this launcher started that have not exited (the processes themselves, not the
        catalogue's ``running`` rows, which a killed process leaves behind). Per service process: with
        several uvicorn workers each counts its own children."""
        with self.lock:
            return sum(1 for p in self.processes.values() if p.poll() is None)

    def reconcile(self) -> list[str]:
        """Nothing to do: a watcher thread records each process's end as it happens (:meth:`launch`)."""
        return []

    def environment(self) -> dict[str, str]:
        """The child's environment: this process's, with the app's catalogue, store and data folder, and
        without the API token under any spelling of its name (the settings read ``SHAPEMINER_API_TOKEN``
        case-insensitively; the flow needs no token, and must not carry it into its parameters). Other
        secrets (database, store) stay: the child files into them."""
        st = self.ctx.settings
        env = {k: v for k, v in self.ctx.environ.items() if k.upper() != "SHAPEMINER_API_TOKEN"}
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
            queue_run(self.ctx.factory, req.name, req.kind, prompt=req.prompt, source=req.folder)
            log_dir = run_dir(self.ctx.settings.data_dir, req.name)
            log_dir.mkdir(parents=True, exist_ok=True)
            with open(log_dir / "launch.log", "ab") as log:
                try:
                    proc = subprocess.Popen(self.command(req), stdout=log, stderr=subprocess.STDOUT,
                                            stdin=subprocess.DEVNULL, env=self.environment())  # fmt: skip
                except OSError as e:
                    raise LaunchError(f"run {req.name}: the mining process did not start ({e.strerror})") from None
            self.processes[req.name] = proc
        threading.Thread(target=self._watch, args=(req.name, proc), daemon=True).start()
        return LaunchResult(req.name, self.name, "queued")

    def _watch(self, name: str, proc: subprocess.Popen[bytes]) -> None:
        """Mark the run failed when its process exits non-zero without having ended the run itself (it died
        before its flow started, or was killed: the heartbeat sweep would say crashed later; this says now)."""
        code = proc.wait()
        if code != 0:
            why = f"the mining process exited with code {code} (its log: launch.log in the run folder)"
            fail_unfinished(self.ctx.factory, name, why, ("queued", "running"))

    def wait(self, name: str, timeout: float) -> int:
        """The exit code of the run's process, waiting up to ``timeout`` seconds (tests, shutdown)."""
        return self.processes[name].wait(timeout)


@LAUNCHERS.register("prefect")
def _prefect(ctx: LaunchContext) -> Launcher:
    return PrefectLauncher(ctx)


@LAUNCHERS.register("subprocess")
def _subprocess(ctx: LaunchContext) -> Launcher:
    return SubprocessLauncher(ctx)


def launcher_name(run_launcher: str, environ: Mapping[str, str]) -> str:
    """The launcher ``SHAPEMINER_RUN_LAUNCHER`` names under ``environ`` (``auto``: prefect when PREFECT_API_URL
    is set, else subprocess)."""
    if run_launcher == "auto":
        return "prefect" if environ.get("PREFECT_API_URL") else "subprocess"
    return run_launcher


def resolve_launcher(ctx: LaunchContext) -> Launcher:
    """The launcher named by ``settings.run_launcher`` (:func:`launcher_name`)."""
    return LAUNCHERS.get(launcher_name(ctx.settings.run_launcher, ctx.environ))(ctx)
