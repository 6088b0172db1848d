"""Run names: the one rule every entry point applies (API, CLI, Prefect flows), and the run folder.

A run name becomes a folder under ``data_dir/runs`` and a catalogue key, and arrives from users (the API,
the CLI, a Prefect deployment's parameters), so it must be a safe slug wherever it enters: a letter or digit
first, then letters, digits, ``.``, ``_`` or ``-``, at most 200 characters, and never ``.`` / ``..`` runs
that could climb out of the runs folder.
"""

from __future__ import annotations

import re
from datetime import UTC, datetime
from pathlib import Path

from miner_core.errors import InputError

RUN_NAME_PATTERN = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,199}$"
_RUN_NAME = re.compile(RUN_NAME_PATTERN)


def slug(text: str) -> str:
    """A name slug of free text (a prompt): lower case, runs of other characters as ``-``."""
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def default_run_name(prompt: str) -> str:
    """The name of a prompt run started without one: ``<prompt slug>-<UTC date>`` (``chair-2026-12-14``)."""
    return f"{slug(prompt)[:150] or 'prompt'}-{datetime.now(UTC):%Y-%m-%d}"


def default_folder_run_name(folder: str | Path) -> str:
    """The name of a folder run started without one: the folder's own name as a slug (``/data/Office
    Chairs`` -> ``office-chairs``), else ``folder-run``; a rerun of the same folder resumes it, and another
    folder does not file into it."""
    return slug(Path(folder).resolve().name)[:200] or "folder-run"


def check_run_name(name: str) -> str:
    """``name`` when it is a safe run name (module docstring); :class:`InputError` naming it otherwise."""
    if not isinstance(name, str) or _RUN_NAME.fullmatch(name) is None or ".." in name:
        raise InputError(
            f"run name {name!r}",
            "not a safe name (a letter or digit, then letters, digits, '.', '_' or '-'; at most 200; no '..')",
        )
    return name


def run_dir(data_dir: str | Path, name: str) -> Path:
    """The folder of run ``name`` under ``data_dir/runs`` (the name checked first)."""
    return Path(data_dir) / "runs" / check_run_name(name)
