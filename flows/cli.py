"""The ``shapeminer`` console script: the library's commands plus the ones that run Prefect flows.

:mod:`miner_core.cli` never imports Prefect; this module adds ``mine`` (the mining flows) to its app.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from miner_core.cli import app, console, err_console, main
from miner_core.errors import ShapeMinerError

__all__ = ["app", "main"]


@app.command()
def mine(
    folder: Annotated[Path | None, typer.Option(help="Folder of images to mine.")] = None,
    masks: Annotated[Path | None, typer.Option(help="Folder of masks matched by file stem.")] = None,
    prompt: Annotated[str | None, typer.Option(help="Text prompt: acquire images first.")] = None,
    source: Annotated[str, typer.Option(help="Source for --prompt: clip-retrieval | wikimedia.")] = "clip-retrieval",
    num_images: Annotated[int, typer.Option(min=1, max=100_000, help="Images to acquire for --prompt.")] = 200,
    name: Annotated[str | None, typer.Option(help="Run name (a rerun with the same name resumes).")] = None,
    min_size: Annotated[int, typer.Option(min=2, help="Smallest cluster reconstructed.")] = 5,
    iters: Annotated[int, typer.Option(min=1, max=100_000, help="Bundle-adjustment steps per cluster.")] = 800,
    dask: Annotated[
        str | None, typer.Option(help="Run the tasks on the Dask cluster at this address (default: a thread pool).")
    ] = None,
) -> None:
    """Mine shapes through the Prefect flow (ephemeral Prefect API unless PREFECT_API_URL is set)."""
    if (folder is None) == (prompt is None):
        raise typer.BadParameter("give exactly one of --folder, --prompt", param_hint="--folder/--prompt")
    from flows.mining import gpu_resources, mine_folder, mine_prompt, with_runner
    from miner_core.settings import get_settings

    address = dask or get_settings().dask_address
    resources = gpu_resources(address)
    if address:
        err_console.print(f"dask {address}: reconstruction " + (f"needs {resources}" if resources else
                      "runs on any worker (no worker declares a GPU resource)"), style="dim")  # fmt: skip

    if folder is not None:
        if not folder.is_dir():
            raise ShapeMinerError(f"{folder}: not a folder")
        summary = with_runner(mine_folder, address)(str(folder.resolve()), str(masks.resolve()) if masks else None,
                              name or folder.resolve().name, min_size, iters, resources)  # fmt: skip
    else:
        assert prompt is not None
        summary = with_runner(mine_prompt, address)(prompt, source, num_images, name, min_size, iters, resources)
    console.print_json(json.dumps(summary))


if __name__ == "__main__":
    main()
