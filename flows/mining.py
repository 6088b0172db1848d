"""Prefect flows of a mining run: thin tasks over :mod:`miner_core.pipeline.mining` (no method code here).

``mine_folder`` and ``mine_prompt`` share one body: [acquire ->] masks -> embed + cluster -> one
``reconstruct`` task per cluster (tag ``gpu``, for a Prefect concurrency limit on GPU workers) -> file
into the catalogue and the store -> the run summary. Only the I/O tasks (acquire, file) retry. Tasks pass
paths and small JSON, never arrays: images, masks and meshes live in the run folder and the store.

Resume: the compute tasks (masks, group, reconstruct) cache on their inputs and their source code
(``INPUTS + TASK_SOURCE``) with persisted results, and their inputs carry a fingerprint of the image and
mask folders (names, sizes, modification times) and of the ``miner_core`` source, so a rerun after a
crash or ``kill -9`` takes every finished task from the cache (Prefect logs ``Cached``) and recomputes
only the rest, while changed images or changed method code recompute. Results persist where Prefect's
result settings say (``PREFECT_RESULTS_LOCAL_STORAGE_PATH``, default ``$PREFECT_HOME/storage``; a shared
block such as S3 for workers on several machines). Filing is idempotent (upserts keyed by run name and
content hashes), so it runs again and adds nothing.
"""

from __future__ import annotations

import contextlib
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from prefect import flow, get_run_logger, task
from prefect.cache_policies import INPUTS, TASK_SOURCE
from prefect.task_runners import ThreadPoolTaskRunner

from miner_core.errors import ShapeMinerError
from miner_core.pipeline.run_names import check_run_name, default_folder_run_name, default_run_name
from miner_core.pipeline.run_names import run_dir as run_dir_of
from miner_core.recon.resources import available_cores, recon_plan
from miner_core.settings import Settings, get_settings

if TYPE_CHECKING:
    from miner_core.catalogue.lifecycle import RunTracker

CACHE = INPUTS + TASK_SOURCE
# tasks at once on this machine's thread pool: one reconstruction per core (miner_core.recon.resources)
LOCAL_WORKERS = recon_plan(available_cores(), available_cores()).workers
GPU_TAG = "gpu"
"""The reconstruct task's tag, for a Prefect concurrency limit on GPU workers (docs/settings.md)."""


class AcquisitionFailed(ShapeMinerError):
    """No source of a prompt run yielded an image (the run is recorded failed with this reason)."""


def _retry_unless(*permanent: type[Exception]) -> Callable[[Any, Any, Any], bool]:
    """A Prefect retry condition: retry a failure unless it is one of ``permanent``, which asking again at once
    would only repeat (the run then reports it at once, not after the retries' delays)."""

    def condition(task: Any, task_run: Any, state: Any) -> bool:
        try:
            state.result()
        except permanent:
            return False
        except Exception:
            return True
        return True

    return condition


@task(retries=2, retry_delay_seconds=5, retry_condition_fn=_retry_unless(AcquisitionFailed))
def acquire_task(
    prompt: str, source: str | None, num_images: int, run_dir: str, run_name: str, settings: dict[str, Any]
) -> str:
    """Download the prompt's images from its source mix (``source``, else the setting ``prompt_source``) into
    ``run_dir/acquired/images``; returns that folder. The yield of each source goes into
    ``acquired/acquisition.json``. When no source yields an image, the run is recorded ``failed`` with the
    reason (each source's answer) and the task raises, instead of a run ``succeeded`` with zero images."""
    from miner_core.acquire.download import DownloadConfig, acquire
    from miner_core.acquire.guard import HostGuard
    from miner_core.acquire.mix import MixedSearch, parse_source_mix
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.lifecycle import RunTracker
    from miner_core.io.atomic import atomic_path
    from miner_core.pipeline.mining import fail_run
    from miner_core.store.schemes import open_store

    st = Settings.from_params(settings)
    out = Path(run_dir) / "acquired"
    search = MixedSearch(parse_source_mix(source or st.prompt_source, num_images))
    cfg = DownloadConfig(concurrency=st.download_concurrency, per_host=st.download_per_host, contact=st.contact)
    guard = HostGuard(st.download_allow_hosts.split(","))
    track = RunTracker(open_catalogue(st.database_url), run_name)
    progress = track.callback("acquire")
    rep = acquire(search.items(prompt, st), out, out / "report.json", guard, open_store(st.store_url), cfg,
                  progress=lambda done, counts: progress(done, max(done, num_images)))  # fmt: skip
    by_source = rep.counts_by_source()
    yields = search.yields(by_source)
    with atomic_path(out / "acquisition.json") as tmp:  # whole or not at all: filing reads it
        tmp.write_text(json.dumps({"sources": yields, "counts": rep.counts()}, indent=1))
    get_run_logger().info("acquired: %s", yields)
    reason = search.failure_reason(by_source)
    if reason is not None:
        fail_run(st.database_url, run_name, "prompt", "acquire", reason, prompt=prompt, settings=settings,
                 counts={"acquisition": yields})  # fmt: skip
        raise AcquisitionFailed(reason)
    return str(out / "images")


# what the preflight does not retry: a local path that is a file, a folder or not ours, and the project's own
# errors (a catalogue behind its migrations, a bad URL), which name their input; an unreachable database or
# S3 endpoint is retried
PERMANENT = (NotADirectoryError, IsADirectoryError, PermissionError, FileExistsError, ShapeMinerError)


@task(retries=2, retry_delay_seconds=5, retry_condition_fn=_retry_unless(*PERMANENT))
def preflight_task(settings: dict[str, Any]) -> None:
    """Fail before any compute when the catalogue is unreachable or behind its migrations, or the store is
    not writable (hours of reconstruction must not end in a filing error)."""
    from miner_core.pipeline.mining import preflight

    st = Settings.from_params(settings)
    preflight(st.database_url, st.store_url)


@task(cache_policy=CACHE, persist_result=True)
def masks_task(
    images_dir: str, masks_dir: str | None, run_dir: str, settings: dict[str, Any], fingerprint: str, run_name: str
) -> dict[str, Any]:
    """The mask folder: the provided one, or masks computed with the configured method (progress written to
    run ``run_name``). ``fingerprint`` (of the folders) is only a cache input."""
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.lifecycle import RunTracker
    from miner_core.pipeline.mining import prepare_masks

    if masks_dir is not None:
        return {"masks": masks_dir, "refused": [], "fallbacks": [], "sources": {}}
    st = Settings.from_params(settings)
    progress = RunTracker(open_catalogue(st.database_url), run_name).callback("masks")
    pm = prepare_masks(Path(images_dir), Path(run_dir), st.mask_method, st.mask_options(), st.strict,
                       progress=progress, cutouts=st.cutout_masks)  # fmt: skip
    return {"masks": str(pm.folder), "refused": pm.refused, "fallbacks": pm.fallbacks, "sources": pm.sources}


@task(cache_policy=CACHE, persist_result=True)
def group_task(
    images_dir: str, masks_dir: str, settings: dict[str, Any], min_size: int, fingerprint: str, run_name: str
) -> dict[str, Any]:
    """Embeddings and clusters of the run's images (JSON of :class:`~miner_core.features.grouping.Grouping`);
    the embedding's progress written to run ``run_name``."""
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.lifecycle import RunTracker
    from miner_core.features.clusterers import ClusterConfig
    from miner_core.features.grouping import group_folder
    from miner_core.features.rigid_groups import RigidGroupConfig

    st = Settings.from_params(settings)
    embedded = RunTracker(open_catalogue(st.database_url), run_name).callback("group")
    g = group_folder(
        Path(images_dir),
        mask_dir=Path(masks_dir),
        backbone=st.backbone,
        weights_dir=st.weights_dir,
        device=st.resolved_device(),
        strict=st.strict,
        cluster=ClusterConfig(min_size=min_size),
        seed=st.seed,
        progress=lambda stage, done, total: embedded(done, total) if stage == "embed" else None,
        register=RigidGroupConfig() if st.merge_registered else None,
    )
    return g.to_json()


@task(tags=[GPU_TAG], cache_policy=(INPUTS - "torch_threads") + TASK_SOURCE, persist_result=True)
def reconstruct_task(
    run_dir: str,
    cluster_id: int,
    files: list[str],
    images_dir: str,
    masks_dir: str,
    settings: dict[str, Any],
    iters: int,
    fingerprint: str,
    backbone: str,
    torch_threads: int = 0,
) -> dict[str, Any]:
    """One cluster end to end with the ``backbone`` the grouping used (so that a fallback is resolved once
    per run, not per cluster); a failure is recorded for the cluster, not raised (the run goes on).
    ``torch_threads`` > 0: torch's intra-op threads in this process (:mod:`miner_core.recon.resources`; not a
    cache input)."""
    from miner_core.features.backbones import resolve_backbone
    from miner_core.pipeline.mining import reconstruct_one

    if torch_threads > 0:
        import torch

        torch.set_num_threads(torch_threads)
    st = Settings.from_params(settings)
    rb = resolve_backbone(backbone, None, st.weights_dir, st.resolved_device(), strict=st.strict)
    res = reconstruct_one(Path(run_dir), cluster_id, files, Path(images_dir), Path(masks_dir), st, iters, rb)
    if "error" in res:
        get_run_logger().warning("cluster %d not reconstructed: %s", cluster_id, res["error"])
    return res


@task(retries=2, retry_delay_seconds=5)
def file_task(
    run_name: str, source_kind: str, images_dir: str, grouping: dict[str, Any], results: dict[int, dict[str, Any]],
    settings: dict[str, Any], prompt: str | None,
) -> dict[str, Any]:  # fmt: skip
    """File the run into the catalogue and the store (objects first, one transaction per cluster)."""
    from miner_core.pipeline.mining import file_run

    st = Settings.from_params(settings)
    return file_run(st.database_url, st.store_url, run_name, source_kind, Path(images_dir), grouping, results,
                    st.accept_max_loss, prompt=prompt, settings=settings,
                    accept_max_disagreeing=st.accept_max_disagreeing,
                    accept_max_asymmetry=st.accept_max_asymmetry)  # fmt: skip


def _settings_json() -> dict[str, Any]:
    """The run's settings as task parameters, secrets left out: Prefect stores parameters, so each task
    reads secrets (S3 keys) from its own worker's environment instead."""
    return get_settings().without_secrets()


def _count_images(folder: str) -> int | None:
    """How many images ``folder`` holds (None when it cannot be listed: the masks task then says why)."""
    from miner_core.io.images import list_images

    try:
        return len(list_images(Path(folder)))
    except ShapeMinerError:
        return None


@contextlib.contextmanager
def _lifecycle(
    settings: dict[str, Any], name: str, source_kind: str, prompt: str | None, source: str | None
) -> Iterator[RunTracker]:
    """The run's row from the flow's first second (status ``running``, the flow run's id), its heartbeat while
    the flow runs, and on an exception the run ``failed`` at the stage in progress with the reason
    (:func:`~miner_core.catalogue.lifecycle.running`; acquisition records its own failure)."""
    from prefect.runtime import flow_run

    from miner_core import __version__
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.lifecycle import running

    st = Settings.from_params(settings)
    with running(open_catalogue(st.database_url), name, source_kind, st.heartbeat_s, prompt=prompt, source=source,
                 settings=settings, versions={"shapeminer": __version__}, flow_run_id=flow_run.id,
                 recorded=(AcquisitionFailed,)) as track:  # fmt: skip
        yield track


def _gather(futures: dict[Any, int], progress: Callable[[int], None], poll_s: float = 1.0) -> dict[int, dict[str, Any]]:
    """Each future's result by its cluster id, calling ``progress(finished)`` whenever clusters finish, in
    whatever order they finish. Polls the futures' states (waiting at most ``poll_s`` on the oldest) instead
    of Prefect's done-callbacks (``as_completed``), which once left a finished cluster out of a run's results
    under load; every future is waited on, so none is dropped."""
    results: dict[int, dict[str, Any]] = {}
    pending = list(futures)
    while pending:
        pending[0].wait(timeout=poll_s)
        finished = [f for f in pending if f.state.is_final()]
        for f in finished:
            results[futures[f]] = f.result()
        if finished:
            pending = [f for f in pending if f not in finished]
            progress(len(results))
    assert len(results) == len(futures), (sorted(results), sorted(futures.values()))
    return results


def _body(images_dir: str, masks: str | None, name: str, source_kind: str, prompt: str | None, min_size: int,
          iters: int, settings: dict[str, Any], resources: dict[str, float] | None,
          track: RunTracker) -> dict[str, Any]:  # fmt: skip
    import dask

    from miner_core.pipeline.mining import (
        cluster_timings,
        code_fingerprint,
        folder_fingerprint,
        group_counts,
        sources_counts,
        with_group_note,
    )

    run_dir = str(run_dir_of(settings["data_dir"], name))
    preflight_task(settings)
    release_orphaned_slots()
    # the cache key of every compute task: the folders' contents and the method code behind the tasks
    print_ = f"{folder_fingerprint(Path(images_dir), Path(masks) if masks else None)}:{code_fingerprint()}"
    n_images = _count_images(images_dir)
    track.begin("masks", total=n_images)
    m = masks_task(images_dir, masks, run_dir, settings, print_, name)
    track.end("masks", done=(n_images or 0) - len(m["refused"]), refused=len(m["refused"]),
              **sources_counts(m.get("sources", {})))  # fmt: skip
    track.begin("group", total=n_images)
    grouping = group_task(images_dir, m["masks"], settings, min_size, print_, name)
    grouping["fallbacks"] = [*m["fallbacks"], *grouping["fallbacks"]]
    counts = group_counts(grouping, min_size)
    track.end("group", **counts)
    track.begin("reconstruct", total=len(grouping["clusters"]), unit="clusters")
    # On this machine's thread pool (LOCAL_WORKERS at once), each reconstruction gets cores // at-once torch
    # threads (miner_core.recon.resources); a Dask worker keeps its own. On a Dask cluster whose GPU workers
    # declare the resource, reconstruction runs only there (one task per GPU unit); the annotation is inert
    # on the thread pool.
    threads = 0 if resources is not None or _on_dask() else recon_plan(len(grouping["clusters"])).torch_threads
    with dask.annotate(resources=resources) if resources else contextlib.nullcontext():
        futures = {
            reconstruct_task.submit(run_dir, c["id"], c["files"], images_dir, m["masks"], settings, iters, print_,
                                    grouping["backbone"], threads): c["id"]
            for c in grouping["clusters"]
        }  # fmt: skip
    results = _gather(futures, lambda n: track.advance("reconstruct", n))
    track.end("reconstruct", done=sum(1 for r in results.values() if "error" not in r),
              clusters=cluster_timings(results))  # fmt: skip
    track.begin("file", total=len(grouping["clusters"]), unit="clusters")
    summary = file_task(name, source_kind, images_dir, grouping, results, settings, prompt)
    track.end("file", done=len(grouping["clusters"]))
    summary = with_group_note(summary, counts)
    if "no_clusters" in summary:
        get_run_logger().warning("run %s: no cluster to reconstruct: %s", name, summary["no_clusters"])
    get_run_logger().info("run %s: %s", name, summary)
    return summary


def release_orphaned_slots(tags: tuple[str, ...] = (GPU_TAG,)) -> dict[str, int]:
    """On this process's own (ephemeral) Prefect API, free the slots that the ``tags``' concurrency limits
    count: ``{tag: slots freed}``. That server keeps its slot leases in memory and runs no service that
    expires them, so a run killed while a reconstruction held a slot (``kill -9``, a lost machine) leaves the
    slot counted in ``PREFECT_HOME``'s database with no lease behind it, and every later run's
    reconstructions would wait for it forever. Called at a flow's start, before any tagged task, when no task
    of this run holds one. Against a Prefect server (``PREFECT_API_URL``) nothing is touched: the server
    expires a dead run's leases itself."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.actions import GlobalConcurrencyLimitUpdate
    from prefect.exceptions import ObjectNotFound
    from prefect.settings import get_current_settings

    if get_current_settings().api.url:
        return {}
    freed: dict[str, int] = {}
    with get_client(sync_client=True) as client:
        for tag in tags:
            try:
                held = client.read_global_concurrency_limit_by_name(f"tag:{tag}").active_slots
            except ObjectNotFound:
                continue
            if held:
                client.update_global_concurrency_limit(f"tag:{tag}", GlobalConcurrencyLimitUpdate(active_slots=0))
                freed[tag] = held
    if freed:
        get_run_logger().warning("freed the concurrency slots a killed run left held: %s", freed)
    return freed


def _on_dask() -> bool:
    """Whether this flow run's tasks go to a Dask cluster (prefect-dask's task runner)."""
    from prefect.context import FlowRunContext

    ctx = FlowRunContext.get()
    return ctx is not None and type(ctx.task_runner).__name__ == "DaskTaskRunner"


def with_runner(fl: Any, dask_address: str | None) -> Any:
    """``fl`` on the default thread pool, or on an existing Dask cluster at ``dask_address`` (prefect-dask)."""
    if not dask_address:
        return fl
    from prefect_dask import DaskTaskRunner

    return fl.with_options(task_runner=DaskTaskRunner(address=dask_address))


def gpu_resources(dask_address: str | None, resource: str = "GPU") -> dict[str, float] | None:
    """``{resource: 1}`` when a worker of the Dask cluster at ``dask_address`` declares ``resource``
    (``dask worker ... --resources GPU=1``): reconstruction is then annotated to need one unit of it. With no
    such worker, None (reconstruction may run on any worker), so that a CPU-only cluster never waits."""
    if not dask_address:
        return None
    from distributed import Client

    with Client(dask_address, timeout=30) as client:
        workers = client.scheduler_info(n_workers=-1)["workers"].values()
        if any(w.get("resources", {}).get(resource, 0) > 0 for w in workers):
            return {resource: 1.0}
    return None


def run_name_of(params: dict[str, Any]) -> str:
    """The run a mining flow's parameters name: ``name``, else a prompt run's ``<prompt slug>-<UTC date>``,
    else a folder run's folder name (:func:`~miner_core.pipeline.run_names.default_folder_run_name`)."""
    if params.get("name"):
        return str(params["name"])
    if params.get("prompt"):
        return default_run_name(str(params["prompt"]))
    return default_folder_run_name(str(params.get("path") or ""))


def flow_run_name() -> str:
    """The name Prefect gives a mining flow run: its run's (:func:`run_name_of`), so a scheduled run reads
    ``chair-2026-12-23`` in the Prefect UI and the worker's log, as in the catalogue and on the ops page, not
    ``debonair-gibbon``."""
    from prefect.runtime import flow_run

    return run_name_of(flow_run.parameters or {})


@flow(name="mine-folder", flow_run_name=flow_run_name, task_runner=ThreadPoolTaskRunner(max_workers=LOCAL_WORKERS))
def mine_folder(
    path: str,
    masks: str | None = None,
    name: str | None = None,
    min_size: int = 5,
    iters: int = 800,
    resources: dict[str, float] | None = None,
) -> dict[str, Any]:
    """Mine the images of a folder (masks matched by stem when given, else computed). Without ``name`` the run
    is named after the folder (``office-chairs``), as ``shapeminer mine --folder`` names it, so a run started
    from the Prefect UI does not file into another folder's run. ``resources``: the Dask resources each
    reconstruction task needs (e.g. ``{"GPU": 1}``; see :func:`gpu_resources`)."""
    # before the catalogue is opened: an unsafe name is refused before anything runs
    name = check_run_name(name or default_folder_run_name(path))
    settings = _settings_json()
    with _lifecycle(settings, name, "folder", None, path) as track:
        return _body(path, masks, name, "folder", None, min_size, iters, settings, resources, track)


@flow(name="mine-prompt", flow_run_name=flow_run_name, task_runner=ThreadPoolTaskRunner(max_workers=LOCAL_WORKERS))
def mine_prompt(prompt: str, source: str | None = None, num_images: int = 200, name: str | None = None,
                min_size: int = 5, iters: int = 800,
                resources: dict[str, float] | None = None) -> dict[str, Any]:  # fmt: skip
    """Mine the images a text prompt finds (acquired first, then as a folder). ``source`` is one registered
    prompt source or a mix with quotas (``wikimedia:200,openverse:100``; default: the setting
    ``prompt_source``, Wikimedia Commons). Without ``name`` the run is
    ``<prompt slug>-<UTC date>`` (as ``POST /api/runs`` names it), so a daily schedule files one run a day
    and a same-day rerun resumes it. An unsafe ``name`` (``../..``) is refused before anything runs."""
    settings = _settings_json()
    name = name or default_run_name(prompt)
    run_dir = str(run_dir_of(settings["data_dir"], name))
    with _lifecycle(settings, name, "prompt", prompt, source) as track:
        track.begin("acquire", total=num_images)
        images = acquire_task(prompt, source, num_images, run_dir, name, settings)
        track.end("acquire", done=_count_images(images) or 0)
        return _body(images, None, name, "prompt", prompt, min_size, iters, settings, resources, track)
