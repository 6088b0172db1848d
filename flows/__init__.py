"""Prefect flows and the console script over :mod:`miner_core`.

Two environment defaults are set before Prefect is imported:

- the ephemeral Prefect API (used when ``PREFECT_API_URL`` is unset) gets 120 s to start instead of
  Prefect's 20 s: on a loaded 2-core machine the subprocess server can take longer, and a run should not
  fail for it (an explicit ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` wins);
- a ``PREFECT_HOME`` that does not exist yet is created with its parents (Prefect creates only the last
  level, and its ephemeral server then fails on its database).
"""

import os
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
if os.environ.get("PREFECT_HOME"):
    Path(os.environ["PREFECT_HOME"]).expanduser().mkdir(parents=True, exist_ok=True)
