"""The ``shapeminer`` command line (typer): the app, its consoles and the helpers its commands share.

Exit codes: 0 success, 2 bad usage (click's usage errors), 1 failure with a one-line ``error:`` message
that names the input at fault. ``SHAPEMINER_DEBUG=1`` shows the traceback of unexpected errors.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TaskID, TextColumn, TimeElapsedColumn

from miner_core.errors import ShapeMinerError
from miner_core.settings import Settings

if TYPE_CHECKING:
    from sqlalchemy.orm import Session, sessionmaker

app = typer.Typer(
    name="shapeminer",
    help="Shape Miner: mine 3D shapes from unannotated image collections (3DMiner).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
PIPED_WIDTH = 240
"""Columns of a table written to a pipe or a file (a cron job's log, ``| grep``), unless ``COLUMNS`` says:
rich's own 80 cut a run list's names and prompts to ``walk…`` and ``sour…``."""


def make_console(stderr: bool = False) -> Console:
    """A rich console: the terminal's width on a terminal, else ``COLUMNS`` or :data:`PIPED_WIDTH`."""
    c = Console(stderr=stderr)
    if not c.is_terminal and not os.environ.get("COLUMNS"):
        c.width = PIPED_WIDTH
    return c


console = make_console()
err_console = make_console(stderr=True)


@contextmanager
def progress() -> Iterator[Callable[[str, int, int], None]]:
    """A rich progress bar (to stderr) driven by ``update(stage, done, total)``."""
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=err_console,
        transient=False,
        disable=not err_console.is_terminal,
    ) as prog:
        tasks: dict[str, TaskID] = {}

        def update(stage: str, done: int, total: int) -> None:
            if stage not in tasks:
                tasks[stage] = prog.add_task(stage, total=total)
            prog.update(tasks[stage], completed=done, total=total)

        yield update



def load_settings() -> Settings:
    """The settings of this process (environment, ``.env``, embedded defaults)."""
    from miner_core.settings import get_settings

    return get_settings()


def catalogue() -> sessionmaker[Session]:
    """A session factory on the catalogue of :func:`load_settings`."""
    from miner_core.catalogue.db import open_catalogue

    return open_catalogue(load_settings().database_url)



def main() -> None:
    """Console-script entry point: runs the app and turns errors into one line and exit code 1."""
    try:
        app()
    except ShapeMinerError as e:
        err_console.print(f"error: {e}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(1)
    except Exception as e:  # unexpected: still one line unless debugging
        if os.environ.get("SHAPEMINER_DEBUG"):
            raise
        err_console.print(f"error: {type(e).__name__}: {e}", highlight=False, markup=False, soft_wrap=True)
        sys.exit(1)
