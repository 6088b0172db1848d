"""What every request handler of one app shares: settings, catalogue, store, launcher, metrics, caches."""

from __future__ import annotations

import contextlib
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

from fastapi import Request
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

from miner_core.acquire.health import SourceHealth
from miner_core.catalogue.lifecycle import sweep_crashed
from miner_core.service.launcher import Launcher, LaunchError
from miner_core.service.metrics import Metrics
from miner_core.settings import Settings
from miner_core.store.base import Store

K = TypeVar("K")
V = TypeVar("V")

STATIC_DIR = Path(__file__).parent / "static"
SWEEP_INTERVAL = 2.0  # seconds between crash sweeps of the runs (a read of runs sweeps first)
RECONCILE_INTERVAL = 30.0  # seconds between looks at the launcher's queued runs (a Prefect API call each)
SOURCE_HEALTH_TTL = 300.0  # seconds between probes of the prompt sources (a readiness probe must not hammer them)
TEMPLATES_DIR = Path(__file__).parent / "templates"
VIEWER_FILE = STATIC_DIR / "vendor" / "model-viewer.min.js"


class LRU(Generic[K, V]):
    """A thread-safe least-recently-used cache bounded by entries (``size``) and, when ``max_bytes`` is given,
    by the summed ``weigh(value)`` of its entries (bytes). The least recently used entries are dropped until
    both bounds hold; a value that alone weighs more than ``max_bytes`` is returned but never kept."""

    def __init__(self, size: int, max_bytes: int | None = None, weigh: Callable[[V], int] | None = None) -> None:
        self.size = size
        self.max_bytes = max_bytes
        self._weigh = weigh if weigh is not None else _len_of
        self._d: OrderedDict[K, tuple[V, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    @property
    def nbytes(self) -> int:
        """The summed weight of the entries held now."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._d)

    def get(self, key: K, make: Callable[[], V]) -> V:
        """The cached value of ``key``, else ``make()`` (computed outside the lock: two racing makers
        compute the same value, the later one is kept)."""
        with self._lock:
            hit = self._d.get(key)
            if hit is not None:
                self._d.move_to_end(key)
                return hit[0]
        value = make()
        weight = self._weigh(value) if self.max_bytes is not None else 0
        if self.max_bytes is not None and weight > self.max_bytes:
            return value
        with self._lock:
            old = self._d.pop(key, None)
            if old is not None:
                self._bytes -= old[1]
            self._d[key] = (value, weight)
            self._bytes += weight
            while len(self._d) > self.size or (self.max_bytes is not None and self._bytes > self.max_bytes):
                _, (_, w) = self._d.popitem(last=False)
                self._bytes -= w
        return value


def _len_of(value: object) -> int:
    return len(value) if isinstance(value, bytes | bytearray | memoryview | str) else 0


def mesh_nbytes(mesh: object) -> int:
    """An estimate of a decoded mesh's memory: its vertex and face arrays (trimesh's derived caches, such
    as normals, come on top and are at most a few times that)."""
    total = 0
    for name in ("vertices", "faces"):
        arr = getattr(mesh, name, None)
        total += int(getattr(arr, "nbytes", 0))
    return total


OVERLAY_CACHE_BYTES = 64 * 2**20  # PNG bytes of rendered overlays
CONVERTED_CACHE_BYTES = 64 * 2**20  # mesh files converted to a format not stored
MESH_CACHE_BYTES = 256 * 2**20  # decoded meshes (vertex + face arrays, :func:`mesh_nbytes`)


@dataclass
class ServiceContext:
    settings: Settings
    factory: sessionmaker[Session]
    store: Store
    launcher: Launcher
    metrics: Metrics
    # decoded meshes by (shape id, store key): 32 at most, and at most MESH_CACHE_BYTES by estimate
    meshes: LRU[tuple[int, str], object] = field(default_factory=lambda: LRU(32, MESH_CACHE_BYTES, mesh_nbytes))
    # overlay PNGs by (shape id, image id, image key): at most OVERLAY_CACHE_BYTES
    overlays: LRU[tuple[int, int, str], bytes] = field(default_factory=lambda: LRU(4096, OVERLAY_CACHE_BYTES))
    # converted mesh files by (shape id, format, source store key): at most CONVERTED_CACHE_BYTES
    converted: LRU[tuple[int, str, str], bytes] = field(default_factory=lambda: LRU(1024, CONVERTED_CACHE_BYTES))
    # held while POST /api/runs counts the runs in progress and starts one, so the cap is not raced past
    launch_lock: threading.Lock = field(default_factory=threading.Lock)
    # the configured prompt sources' answers, probed at most every SOURCE_HEALTH_TTL seconds (/readyz)
    sources: SourceHealth | None = None
    _last_sweep: float = -float("inf")
    _last_reconcile: float = -float("inf")
    _sweep_lock: threading.Lock = field(default_factory=threading.Lock)

    def __post_init__(self) -> None:
        if self.sources is None:
            self.sources = SourceHealth(self.settings, SOURCE_HEALTH_TTL)

    def sweep(self) -> None:
        """Mark crashed the running runs whose heartbeat stopped (:func:`~.lifecycle.sweep_crashed`), at most
        once every :data:`SWEEP_INTERVAL` seconds, and failed the queued runs whose launch ended without
        starting them (:meth:`Launcher.reconcile`), at most once every :data:`RECONCILE_INTERVAL`; called
        before runs are read (API, pages, /metrics). A sweep that fails (the database away, Prefect not
        answering) is left to the next one and to the read that follows, which reports the database."""
        now = time.monotonic()
        with self._sweep_lock:
            if now - self._last_sweep < SWEEP_INTERVAL:
                return
            self._last_sweep = now
            reconcile = now - self._last_reconcile >= RECONCILE_INTERVAL
            if reconcile:
                self._last_reconcile = now
        with contextlib.suppress(SQLAlchemyError):
            sweep_crashed(self.factory, self.settings.heartbeat_timeout_s)
        if reconcile:
            with contextlib.suppress(SQLAlchemyError, LaunchError):
                self.launcher.reconcile()

    def flow_run_url(self, flow_run_id: str | None) -> str | None:
        """The Prefect UI's page of a flow run (``SHAPEMINER_PREFECT_UI_URL``, else from ``PREFECT_API_URL``)."""
        base = self.settings.prefect_ui_base()
        return f"{base}/runs/flow-run/{flow_run_id}" if base and flow_run_id else None

    @property
    def viewer_available(self) -> bool:
        """Whether the vendored 3D viewer bundle (``make vendor``) is installed."""
        return VIEWER_FILE.is_file()


def get_ctx(request: Request) -> ServiceContext:
    """FastAPI dependency: the app's :class:`ServiceContext`."""
    ctx: ServiceContext = request.app.state.ctx
    return ctx
