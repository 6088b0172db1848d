"""Skip a test whose tool is missing, or fail it where CI requires the tool (``<VAR>=1``)."""

from __future__ import annotations

import os

import pytest


def need(ok: bool, reason: str, required_by: str) -> None:
    """Nothing when ``ok``; else skip with ``reason``, or fail when the environment sets ``required_by`` to 1."""
    if not ok:
        if os.environ.get(required_by) == "1":
            pytest.fail(f"{required_by}=1 but {reason}")
        pytest.skip(reason)
