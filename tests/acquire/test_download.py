"""The downloader's report checkpoints: saved each time the results pass a multiple of CHECKPOINT_EVERY, even
when completions arrive in batches that jump over the exact multiple."""

from __future__ import annotations

import concurrent.futures
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest

from miner_core.acquire import download
from miner_core.acquire.download import CHECKPOINT_EVERY, DownloadConfig, Item, Report, acquire
from miner_core.acquire.guard import HostGuard


def _saves(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    """The number of items in the report at each save."""
    saved: list[int] = []
    real = Report.save

    def save(self: Report, path: Path) -> None:
        saved.append(len(self.items))
        real(self, path)

    monkeypatch.setattr(Report, "save", save)
    return saved


def _whole_windows(monkeypatch: pytest.MonkeyPatch) -> None:
    """Make the downloader see its completions a whole window at a time (8 items with concurrency=2)."""

    def wait_all(fs: Iterable[Any], return_when: str = "") -> Any:
        return concurrent.futures.wait(fs, return_when=concurrent.futures.ALL_COMPLETED)

    monkeypatch.setattr(download, "wait", wait_all)


def _items(n: int) -> list[Item]:
    return [Item(f"ftp://127.0.0.1/{i}.jpg") for i in range(n)]  # skipped at once: nothing is contacted


def test_a_batch_jumping_past_a_multiple_still_checkpoints(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    assert CHECKPOINT_EVERY == 50
    _whole_windows(monkeypatch)  # done goes 8, 16, ..., 48, 56, ...: never exactly 50 or 100
    saved = _saves(monkeypatch)
    seen: list[int] = []
    cfg = DownloadConfig(concurrency=2, per_host=2)
    rep = acquire(_items(110), tmp_path / "out", tmp_path / "report.json", HostGuard(), None, cfg,
                  progress=lambda done, counts: seen.append(done))  # fmt: skip
    assert seen == [*range(8, 105, 8), 110]
    assert saved == [56, 104, 110]  # crossing 50, crossing 100, the end
    assert rep.counts() == {"skipped": 110}


def test_one_checkpoint_per_multiple_as_results_arrive(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    saved = _saves(monkeypatch)
    acquire(_items(120), tmp_path / "out", tmp_path / "report.json", HostGuard(), None,
            DownloadConfig(concurrency=2, per_host=2))  # fmt: skip
    assert len(saved) == 3 and 50 <= saved[0] < 100 <= saved[1] <= saved[2] == 120, saved  # 50, 100, the end
