"""The downloader: many URLs, concurrently, each ending with a recorded status and reason.

Statuses: ``ok`` (decoded, stored, written to ``out/images/<sha256>.jpg``: the original bytes of an RGB
JPEG that needed no change, else a re-encoded JPEG; a cut-out, an image with transparency, as
``<sha256>.png`` with its alpha, which the masks stage takes as its mask), ``duplicate`` (the same bytes,
or a perceptual hash within ``near_duplicate_bits`` of an image already kept, under another URL),
``skipped`` (blocked by the SSRF guard, not an http(s) URL, opted out, not a regular file) and ``failed``
(network, HTTP, size, type, decode).
Local files are read only for items marked ``local`` (:func:`~miner_core.acquire.sources.folder_items` is
the only source that marks them): a regular file, at most ``fetch.max_bytes`` bytes, read bounded. Every
other item is a URL that must be http(s): ``file://``, a bare path, ``ftp://``, ``data:`` ... are
``skipped`` without reading anything or connecting anywhere. URLs are fetched through
:func:`~miner_core.acquire.fetch.guarded_client`, connections pinned to addresses the guard vetted.
A thread pool fetches with at most ``per_host`` connections per host; work is submitted in a bounded
window, so memory stays bounded whatever the number of URLs. The report (``{"items": [...], "counts"}``)
is rewritten atomically each time the results pass a multiple of ``CHECKPOINT_EVERY`` (50), and at the
end; a rerun with the same report fetches nothing that ended ``ok``, ``duplicate`` or ``skipped``
(``failed`` URLs are tried again).
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import threading
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from urllib.parse import urlsplit

import httpx

from miner_core import __version__
from miner_core.acquire.decode import Decoded, Refused, decode, encode_jpeg, encode_png
from miner_core.acquire.fetch import FetchConfig, fetch, guarded_client
from miner_core.acquire.guard import HostGuard
from miner_core.io.phash import NEAR_DUPLICATE_BITS, phash_distance
from miner_core.store.base import Store

FINAL = ("ok", "duplicate", "skipped")
STATUSES = ("ok", "duplicate", "skipped", "failed")  # every status an item can end with, in report order
CHECKPOINT_EVERY = 50  # the report is saved each time this many more items have ended (and at the end)


@dataclass(frozen=True)
class Item:
    """A URL to acquire, with what its source knows of it; ``local`` marks ``url`` as a path to a local file
    (only the folder source sets it: an item from anywhere else is never read from disk)."""

    url: str
    caption: str | None = None
    licence: str | None = None
    attribution: str | None = None
    local: bool = False
    source: str | None = None  # the registered source that named it (wikimedia, openverse, ...), for yields


@dataclass
class Result:
    """One line of the report."""

    url: str
    status: str
    reason: str | None = None
    sha256: str | None = None
    path: str | None = None
    store_key: str | None = None
    phash: str | None = None
    width: int | None = None
    height: int | None = None
    caption: str | None = None
    licence: str | None = None
    attribution: str | None = None
    source: str | None = None


@dataclass(frozen=True)
class DownloadConfig:
    """Options of :func:`acquire`."""

    concurrency: int = 16
    per_host: int = 4
    min_side: int = 64
    max_side: int | None = 1024
    max_pixels: int = 40_000_000
    near_duplicate_bits: int = NEAR_DUPLICATE_BITS
    keep_originals: bool = False
    contact: str = "shapeminer@example.org"
    fetch: FetchConfig = field(default_factory=FetchConfig)

    @property
    def user_agent(self) -> str:
        return f"ShapeMiner/{__version__} (+{self.contact})"


@dataclass
class Report:
    """All results, by URL, in first-seen order."""

    items: dict[str, Result] = field(default_factory=dict)

    def counts(self) -> dict[str, int]:
        return dict(Counter(r.status for r in self.items.values()))

    def counts_by_source(self) -> dict[str, dict[str, int]]:
        """Statuses per source (the acquisition yield of each; ``unknown`` for items without one)."""
        out: dict[str, Counter[str]] = {}
        for r in self.items.values():
            out.setdefault(r.source or "unknown", Counter())[r.status] += 1
        order = {st: k for k, st in enumerate(STATUSES)}
        return {k: dict(sorted(v.items(), key=lambda kv: order.get(kv[0], len(order)))) for k, v in sorted(out.items())}

    def to_json(self) -> dict[str, object]:
        return {"items": [asdict(r) for r in self.items.values()], "counts": self.counts(),
                "by_source": self.counts_by_source()}  # fmt: skip

    def save(self, path: Path) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.to_json(), indent=1))
        tmp.replace(path)

    @classmethod
    def load(cls, path: Path) -> Report:
        if not path.is_file():
            return cls()
        data = json.loads(path.read_text())
        return cls({d["url"]: Result(**d) for d in data.get("items", [])})


class _Dedupe:
    def __init__(self, report: Report) -> None:
        self.lock = threading.Lock()
        self.sha = {r.sha256: r.url for r in report.items.values() if r.status == "ok" and r.sha256}
        self.phash = [(r.phash, r.url) for r in report.items.values() if r.status == "ok" and r.phash]

    def claim(self, sha: str, phash: str, bits: int, url: str) -> str | None:
        """None when new (and now claimed), else the reason it is a duplicate."""
        with self.lock:
            if sha in self.sha:
                return f"same bytes as {self.sha[sha]}"
            for other, u in self.phash:
                if phash_distance(other, phash) <= bits:
                    return f"near duplicate of {u} (perceptual hash)"
            self.sha[sha] = url
            self.phash.append((phash, url))
            return None


class _NotRead(Exception):
    def __init__(self, status: str, reason: str) -> None:
        super().__init__(reason)
        self.status, self.reason = status, reason


def _read_local(path: Path, max_bytes: int) -> bytes:
    """The bytes of the regular file ``path``, at most ``max_bytes`` of them (read bounded); _NotRead for a
    FIFO, device, folder ..., a larger file or one that cannot be read."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):
            raise _NotRead("skipped", "not a regular file")
        # O_NONBLOCK: a FIFO swapped in after the stat does not block the open; fstat then refuses it
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_NOCTTY", 0))
        with os.fdopen(fd, "rb") as f:
            st = os.fstat(f.fileno())
            if not stat.S_ISREG(st.st_mode):
                raise _NotRead("skipped", "not a regular file")
            if st.st_size > max_bytes:
                raise _NotRead("failed", f"too large: {st.st_size} > {max_bytes} bytes")
            data = f.read(max_bytes + 1)
    except OSError as e:
        raise _NotRead("failed", f"cannot read file ({e.strerror or e})") from None
    if len(data) > max_bytes:
        raise _NotRead("failed", f"too large: more than {max_bytes} bytes")
    return data


class _HostSlots:
    """The per-host slot: at most ``per_host`` fetches at a time to one host (the URL's hostname, lower-cased);
    safe to use from the pool's threads."""

    def __init__(self, per_host: int) -> None:
        self.per_host = per_host
        self.hosts: dict[str, threading.Semaphore] = {}
        self.lock = threading.Lock()

    def slot(self, url: str) -> threading.Semaphore:
        host = (urlsplit(url).hostname or "").lower()
        with self.lock:
            return self.hosts.setdefault(host, threading.Semaphore(self.per_host))


@dataclass(frozen=True)
class _Fetcher:
    """The fetch-and-store of one item, called from the pool's threads: what it shares between them (the
    host slots, the dedupe claims) is locked; the store and the image folder take content-named files."""

    client: httpx.Client
    guard: HostGuard
    cfg: DownloadConfig
    slots: _HostSlots
    dedupe: _Dedupe
    img_dir: Path
    store: Store | None

    def __call__(self, item: Item) -> Result:
        """The item's result; a bad item never ends the run: any exception is recorded as ``failed``."""
        try:
            res = self.work(item)
        except Exception as e:  # a bad item never ends the run: it is recorded
            res = Result(item.url, "failed", f"{type(e).__name__}: {e}")
        res.source = item.source
        return res

    def read(self, item: Item) -> bytes | Result:
        """The item's bytes (a local file read bounded, or a guarded fetch in its host's slot), or its result
        when they cannot be had."""
        if item.local:
            try:
                return _read_local(Path(item.url), self.cfg.fetch.max_bytes)
            except _NotRead as e:
                return Result(item.url, e.status, e.reason)
        with self.slots.slot(item.url):
            got = fetch(self.client, item.url, self.guard, self.cfg.fetch)
        if got.status != "ok":
            return Result(item.url, got.status, got.reason)
        assert got.data is not None
        return got.data

    def work(self, item: Item) -> Result:
        """Read, decode, deduplicate and keep one item."""
        data = self.read(item)
        if isinstance(data, Result):
            return data
        cfg = self.cfg
        try:
            dec = decode(data, cfg.min_side, cfg.max_pixels, cfg.max_side)
        except Refused as e:
            return Result(item.url, "failed", str(e))
        sha = hashlib.sha256(data).hexdigest()
        res = Result(item.url, "ok", None, sha, None, None, dec.phash, dec.rgb.shape[1], dec.rgb.shape[0],
                     item.caption, item.licence, item.attribution)  # fmt: skip
        dup = self.dedupe.claim(sha, dec.phash, cfg.near_duplicate_bits, item.url)
        if dup is not None:
            res.status, res.reason = "duplicate", dup
            return res
        self.keep(res, data, dec)
        return res

    def keep(self, res: Result, data: bytes, dec: Decoded) -> None:
        """Write the kept image as ``img_dir/<sha256>.jpg`` (a cut-out: ``.png`` with its alpha) atomically and into
        the store (with the original when ``keep_originals``), recording where in ``res``."""
        if dec.rgba is not None:
            kept, ext = encode_png(dec.rgba), ".png"
        else:
            kept, ext = (data if dec.unchanged else encode_jpeg(dec.rgb)), ".jpg"
        path = self.img_dir / f"{res.sha256}{ext}"
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_bytes(kept)
        tmp.replace(path)
        res.path = str(path)
        if self.store is not None:
            res.store_key = self.store.put(kept, "images", ext)
            if self.cfg.keep_originals:
                self.store.put(data, "originals", f".{dec.format}")


@dataclass
class _Checkpoints:
    """The report checkpoints: records each batch of finished results in the report, calls ``progress``, and
    saves the report each time the results pass a multiple of ``CHECKPOINT_EVERY`` (even when a batch jumps
    past it). Used from the submitting thread only."""

    report: Report
    path: Path
    progress: Callable[[int, dict[str, int]], None] | None
    done: int = 0
    checkpointed: int = 0  # the multiple of CHECKPOINT_EVERY the report was last saved at

    def record(self, finished: Iterable[Future[Result]]) -> None:
        for f in finished:
            r = f.result()
            self.report.items[r.url] = r
            self.done += 1
        if self.progress is not None:
            self.progress(self.done, self.report.counts())
        if self.done // CHECKPOINT_EVERY > self.checkpointed:  # crossed a multiple, even when a batch jumps past it
            self.checkpointed = self.done // CHECKPOINT_EVERY
            self.report.save(self.path)


def _todo(items: Iterable[Item], report: Report) -> Iterator[Item]:
    """The items not already ended ``ok``, ``duplicate`` or ``skipped`` in ``report`` (checked lazily, as each
    item is taken)."""
    for it in items:
        prev = report.items.get(it.url)
        if prev is not None and prev.status in FINAL:
            continue
        yield it


def _finished_batches(
    pool: ThreadPoolExecutor, work: Callable[[Item], Result], items: Iterator[Item], window: int
) -> Iterator[set[Future[Result]]]:
    """The window of submitted futures: keeps at most ``window`` items submitted to ``pool``, taking more from
    ``items`` as they finish; yields each batch of futures that finished together."""
    pending: set[Future[Result]] = set()
    exhausted = False
    while pending or not exhausted:
        while not exhausted and len(pending) < window:
            try:
                pending.add(pool.submit(work, next(items)))
            except StopIteration:
                exhausted = True
        if not pending:
            break
        finished, pending = wait(pending, return_when=FIRST_COMPLETED)
        yield finished


def acquire(
    items: Iterable[Item],
    out_dir: Path,
    report_path: Path,
    guard: HostGuard,
    store: Store | None = None,
    cfg: DownloadConfig | None = None,
    progress: Callable[[int, dict[str, int]], None] | None = None,
) -> Report:
    """Acquire ``items`` into ``out_dir/images`` (and ``store``); see the module docstring."""
    cfg = cfg or DownloadConfig()
    report = Report.load(report_path)
    dedupe = _Dedupe(report)
    img_dir = out_dir / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    slots = _HostSlots(cfg.per_host)
    checkpoints = _Checkpoints(report, report_path, progress)
    limits = httpx.Limits(max_connections=cfg.concurrency, max_keepalive_connections=cfg.concurrency)
    with guarded_client(guard, headers={"User-Agent": cfg.user_agent}, limits=limits) as client:
        fetcher = _Fetcher(client, guard, cfg, slots, dedupe, img_dir, store)
        window = max(4 * cfg.concurrency, 8)
        with ThreadPoolExecutor(max_workers=cfg.concurrency) as pool:
            for finished in _finished_batches(pool, fetcher, iter(_todo(items, report)), window):
                checkpoints.record(finished)
    report.save(report_path)
    return report
