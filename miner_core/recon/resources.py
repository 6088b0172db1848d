"""How many reconstructions run at once on one machine, and with how many torch threads each.

Measured on 2 CPU cores (``shapeminer bench --suite concurrency``, benchmarks/concurrency.md; 8 clusters):
all of a run's clusters started together, each with torch's default of one thread per core, oversubscribe the
cores (175 s); one at a time leaves the second core idle through the optimiser's many small ops (146 s);
two at once with one thread each: 107 s. The rule: on CPUs, ``min(clusters, cores)`` reconstructions at once
with ``max(1, cores // at-once)`` torch threads each; on GPUs, one reconstruction per GPU at a time, the
host's threads split between them (a cluster's step is too small to share a card usefully without batching).
The flows' thread pool runs one task per core; ``reconstruct_task`` sets the threads.
"""

from __future__ import annotations

import os
from dataclasses import dataclass


@dataclass(frozen=True)
class ReconPlan:
    """``workers`` reconstructions at once, each with ``torch_threads`` intra-op threads."""

    workers: int
    torch_threads: int


def available_cores() -> int:
    """CPU cores this process may use (its affinity mask where the OS has one, else the CPU count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def recon_plan(clusters: int, cores: int | None = None, gpus: int = 0, override: int = 0) -> ReconPlan:
    """The plan of the module docstring for ``clusters`` reconstructions on ``cores`` cores (default: those
    available) and ``gpus`` GPUs; ``override`` > 0 fixes the number at once."""
    n_cores = cores if cores is not None else available_cores()
    if override > 0:
        workers = override
    elif gpus > 0:
        workers = gpus
    else:
        workers = n_cores
    workers = max(1, min(workers, max(clusters, 1)))
    return ReconPlan(workers=workers, torch_threads=max(1, n_cores // workers))
