"""Running ``shapeminer`` as a user does: a fresh process of the console script's module (``flows.cli``)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path


def run(*args: str, cwd: Path | None = None, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    """``shapeminer *args`` in a new process (this interpreter), stdout and stderr captured, 300 s at most;
    ``env`` is added to this environment (without ``SHAPEMINER_DEBUG``: errors are one line)."""
    e = {**os.environ, **(env or {})}
    e.pop("SHAPEMINER_DEBUG", None)
    return subprocess.run(
        [sys.executable, "-m", "flows.cli", *args], capture_output=True, text=True, cwd=cwd, env=e, timeout=300
    )
