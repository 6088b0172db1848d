"""Prefect flows and the console script over :mod:`miner_core`.

The ephemeral Prefect API (used when ``PREFECT_API_URL`` is unset) gets 120 s to start instead of
Prefect's 20 s: on a loaded 2-core machine the subprocess server can take longer, and a run should not
fail for it. An explicit ``PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS`` wins.
"""

import os

os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
