"""The environment defaults ``flows`` sets before Prefect is imported (``flows/__init__.py``), read back as
Prefect's own settings resolve them, in a fresh interpreter each."""

import os
import subprocess
import sys

import pytest

PROBE = (
    "import flows\n"
    "from prefect.settings import get_current_settings\n"
    "s = get_current_settings().server\n"
    "print(s.analytics_enabled, s.ephemeral.startup_timeout_seconds)\n"
)


def _probe(**env: str) -> str:
    base = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_SERVER_")}
    out = subprocess.run([sys.executable, "-c", PROBE], env={**base, **env}, capture_output=True, text=True,
                         check=True, timeout=120)  # fmt: skip
    return out.stdout.strip()


def test_defaults_no_telemetry_and_a_longer_startup() -> None:
    assert _probe() == "False 120"


@pytest.mark.parametrize(("analytics", "timeout"), [("true", "45"), ("false", "300")])
def test_explicit_values_win(analytics: str, timeout: str) -> None:
    got = _probe(PREFECT_SERVER_ANALYTICS_ENABLED=analytics, PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=timeout)
    assert got == f"{analytics == 'true'} {timeout}"
