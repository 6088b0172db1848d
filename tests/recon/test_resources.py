"""The reconstruction concurrency rule (miner_core.recon.resources) in closed form."""

from __future__ import annotations

import pytest

from miner_core.recon.resources import ReconPlan, available_cores, recon_plan


@pytest.mark.parametrize(
    ("clusters", "cores", "gpus", "override", "plan"),
    [
        (8, 2, 0, 0, ReconPlan(2, 1)),  # the demo on 2 cores: 2 at once, 1 torch thread each
        (1, 2, 0, 0, ReconPlan(1, 2)),  # one cluster gets every core
        (3, 8, 0, 0, ReconPlan(3, 2)),
        (20, 16, 0, 0, ReconPlan(16, 1)),
        (8, 16, 1, 0, ReconPlan(1, 16)),  # one per GPU
        (8, 16, 2, 0, ReconPlan(2, 8)),
        (8, 2, 0, 4, ReconPlan(4, 1)),  # SHAPEMINER_RECON_CONCURRENCY-style override
        (0, 4, 0, 0, ReconPlan(1, 4)),
    ],
)
def test_recon_plan(clusters: int, cores: int, gpus: int, override: int, plan: ReconPlan) -> None:
    assert recon_plan(clusters, cores, gpus, override) == plan


def test_available_cores_is_at_least_one() -> None:
    assert 1 <= available_cores() <= 4096
