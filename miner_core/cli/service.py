"""Commands that gather, serve and measure: ``acquire``, ``serve``, ``bench``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from miner_core.cli.app import app, console, err_console, load_settings, progress


@app.command()
def acquire(
    out: Annotated[
        Path, typer.Option("--out", help="Output folder (images/<sha256>.jpg; cut-outs with transparency .png).")
    ],
    report: Annotated[Path, typer.Option("--report", help="Report JSON (also the resume state).")],
    prompt: Annotated[str | None, typer.Option(help="Text prompt for a search source.")] = None,
    source: Annotated[
        str | None,
        typer.Option(
            help="Source(s) for --prompt: wikimedia | openverse | captions | clip-retrieval, or a mix with "
            "quotas, wikimedia:200,openverse:100 (default: SHAPEMINER_PROMPT_SOURCE)."
        ),
    ] = None,
    num_images: Annotated[int, typer.Option(min=1, max=100_000, help="Images to ask the source for.")] = 200,
    urls: Annotated[Path | None, typer.Option(help="URL list: .txt, .csv, .tsv, .jsonl or .parquet.")] = None,
    folder: Annotated[Path | None, typer.Option(help="Folder of images (recursive).")] = None,
    to_store: Annotated[bool, typer.Option("--store/--no-store", help="Also put images in the object store.")] = True,
    keep_originals: Annotated[bool, typer.Option(help="Also store the downloaded bytes as they came.")] = False,
) -> None:
    """Acquire images by prompt, URL list or folder: every item ends ok, duplicate, skipped or failed."""
    from miner_core.acquire.download import DownloadConfig
    from miner_core.acquire.download import acquire as run_acquire
    from miner_core.acquire.guard import HostGuard
    from miner_core.acquire.mix import MixedSearch, parse_source_mix
    from miner_core.acquire.sources import SOURCES
    from miner_core.store.schemes import open_store

    st = load_settings()
    given = [x is not None for x in (prompt, urls, folder)]
    if sum(given) != 1:
        raise typer.BadParameter(
            "give exactly one of --prompt, --urls, --folder", param_hint="--prompt/--urls/--folder"
        )
    guard = HostGuard(st.download_allow_hosts.split(","))
    search = None
    if prompt is not None:
        search = MixedSearch(parse_source_mix(source or st.prompt_source, num_images))
        items = search.items(prompt, st)
    elif urls is not None:
        items = SOURCES.get("urls")(urls)
    else:
        assert folder is not None
        items = SOURCES.get("folder")(folder)
    cfg = DownloadConfig(
        concurrency=st.download_concurrency,
        per_host=st.download_per_host,
        contact=st.contact,
        keep_originals=keep_originals,
    )
    store = open_store(st.store_url) if to_store else None
    with progress() as update:
        rep = run_acquire(items, out, report, guard, store, cfg, progress=lambda d, c: update("acquire", d, d))
    counts = rep.counts()
    if search is not None:
        for name, y in search.yields(rep.counts_by_source()).items():
            err_console.print(f"{name}: " + ", ".join(f"{k} {v}" for k, v in y.items()), style="dim")
    console.print(
        ", ".join(f"{k} {counts.get(k, 0)}" for k in ("ok", "duplicate", "skipped", "failed")) + f" -> {report}"
    )


@app.command()
def bench(
    suite: Annotated[
        str,
        typer.Option(
            help="Benchmark suite: synth | metrics | geometry | perturbed | speed | features | real | threshold | "
            "ladder | acquire | captions | service | lifecycle | concurrency (miner_core.bench.runner.SUITES)."
        ),
    ],
    json_file: Annotated[Path | None, typer.Option("--json", help="Also write the JSON here.")] = None,
    out: Annotated[Path, typer.Option(help="Folder for <suite>.json and <suite>.md.")] = Path("benchmarks"),
) -> None:
    """Run a benchmark suite and write its figures (JSON + Markdown, with the machine) to benchmarks/.

    The suites' progress lines go to stderr."""
    import logging
    import sys

    from miner_core.bench.runner import run_suite

    bench_log = logging.getLogger("miner_core.bench")
    bench_log.setLevel(logging.INFO)
    bench_log.addHandler(logging.StreamHandler(sys.stderr))
    res = run_suite(suite, out_dir=out, json_path=json_file)
    console.print_json(json.dumps(res["summary"]))


@app.command()
def serve(
    host: Annotated[
        str | None, typer.Option(help="Address to bind (default: SHAPEMINER_SERVE_HOST, 127.0.0.1).")
    ] = None,
    port: Annotated[
        int | None, typer.Option(min=1, max=65535, help="TCP port (default: SHAPEMINER_SERVE_PORT, 8000).")
    ] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, max=64, help="Worker processes (default: SHAPEMINER_SERVE_WORKERS, 1).")
    ] = None,
) -> None:
    """Serve the catalogue: the JSON API (OpenAPI at /openapi.json), the gallery at /, the ops page at /ops."""
    from miner_core.service.app import check_startup, create_app
    from miner_core.service.server import serve as run_server

    st = load_settings()
    check_startup(st)  # before binding, and before several workers would each fail on it
    h, p = host or st.serve_host, port or st.serve_port
    writes = "enabled" if st.api_token is not None and st.api_token.get_secret_value() else "disabled (no API token)"
    err_console.print(f"serving the catalogue on http://{h}:{p} (writes {writes})", markup=False, highlight=False)
    n = workers or st.serve_workers
    # one process: build the app here, so that a bad catalogue fails before binding; several: each worker
    # builds its own from the same environment
    run_server(create_app(st) if n == 1 else None, h, p, workers=n)
