"""Prefect flows and the console script over :mod:`miner_core`.

Three environment defaults are set before Prefect is imported:

- the ephemeral Prefect API (used when ``PREFECT_API_URL`` is unset) gets 120 s to start instead of
  Prefect's 20 s: on a loaded 2-core machine the subprocess server can take longer, and a run should not
  fail for it (an explicit ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` wins);
- a ``PREFECT_HOME`` that does not exist yet is created with its parents (Prefect creates only the last
  level, and its ephemeral server then fails on its database);
- the ephemeral server sends Prefect no usage data (``PREFECT_SERVER_ANALYTICS_ENABLED=false``; Prefect's
  default is on): it runs inside a mining command, which should not call outside the machine unasked, and on
  a machine without internet every run logged an ERROR for the failed call. ``true`` turns it back on.
"""

import os
from pathlib import Path

os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
if os.environ.get("PREFECT_HOME"):
    Path(os.environ["PREFECT_HOME"]).expanduser().mkdir(parents=True, exist_ok=True)
