"""What every request handler of one app shares: settings, catalogue, store, launcher, metrics, caches."""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

from fastapi import Request
from sqlalchemy.orm import Session, sessionmaker

from miner_core.service.launcher import Launcher
from miner_core.service.metrics import Metrics
from miner_core.settings import Settings
from miner_core.store.base import Store

K = TypeVar("K")
V = TypeVar("V")

STATIC_DIR = Path(__file__).parent / "static"
TEMPLATES_DIR = Path(__file__).parent / "templates"
VIEWER_FILE = STATIC_DIR / "vendor" / "model-viewer.min.js"


class LRU(Generic[K, V]):
    """A small thread-safe least-recently-used cache (decoded meshes, overlay PNGs)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._d: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: K, make: Callable[[], V]) -> V:
        with self._lock:
            if key in self._d:
                self._d.move_to_end(key)
                return self._d[key]
        value = make()  # outside the lock: two racing makers compute the same value
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)
        return value


@dataclass
class ServiceContext:
    settings: Settings
    factory: sessionmaker[Session]
    store: Store
    launcher: Launcher
    metrics: Metrics
    meshes: LRU[tuple[int, str], object] = field(default_factory=lambda: LRU(32))
    overlays: LRU[tuple[int, int, str], bytes] = field(default_factory=lambda: LRU(512))

    @property
    def viewer_available(self) -> bool:
        """Whether the vendored 3D viewer bundle (``make vendor``) is installed."""
        return VIEWER_FILE.is_file()


def get_ctx(request: Request) -> ServiceContext:
    """FastAPI dependency: the app's :class:`ServiceContext`."""
    ctx: ServiceContext = request.app.state.ctx
    return ctx
