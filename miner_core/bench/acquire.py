"""The ``acquire`` benchmark suite: images per second from a loopback host, and peak memory.

A threaded HTTP/1.1 server in its own process on 127.0.0.1 serves 600 distinct JPEGs (256 x 192); the
downloader fetches, checks, decodes, hashes, dedupes and stores them (file store in a temporary folder)
with the default concurrency. The host's port is allow-listed, as a private mirror would be.
"""

from __future__ import annotations

import io
import tempfile
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image

from miner_core.bench.common import peak_rss_mib


def _images(n: int, seed: int = 0) -> list[bytes]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        arr = rng.integers(0, 255, (192, 256, 3), dtype=np.uint8)
        buf = io.BytesIO()
        Image.fromarray(arr).save(buf, format="JPEG", quality=90)
        out.append(buf.getvalue())
    return out


def _serve(n: int, port_queue: Any) -> None:
    """The image host, in its own process (as a real host would be): serves ``n`` distinct JPEGs."""
    files = _images(n)

    class Handler(BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"  # keep-alive, as real hosts

        def log_message(self, *args: Any) -> None:
            pass

        def do_GET(self) -> None:
            body = files[int(self.path.strip("/").split(".")[0])]
            self.send_response(200)
            self.send_header("Content-Type", "image/jpeg")
            self.send_header("Content-Length", str(len(body)))
            self.end_headers()
            self.wfile.write(body)

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    srv.daemon_threads = True
    port_queue.put(srv.server_address[1])
    srv.serve_forever()


def bench_acquire(n: int = 600) -> dict[str, Any]:
    """See the module docstring."""
    import multiprocessing as mp

    from miner_core.acquire.download import DownloadConfig, Item, acquire
    from miner_core.acquire.guard import HostGuard
    from miner_core.store.file import FileStore

    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    host = ctx.Process(target=_serve, args=(n, q), daemon=True)
    host.start()
    try:
        port = q.get(timeout=60)
        with tempfile.TemporaryDirectory() as tmp:
            items = [Item(f"http://127.0.0.1:{port}/{i}.jpg") for i in range(n)]
            cfg = DownloadConfig(per_host=16)
            t0 = time.perf_counter()
            rep = acquire(items, Path(tmp) / "out", Path(tmp) / "r.json", HostGuard([f"127.0.0.1:{port}"]),
                          FileStore(f"file://{tmp}/store"), cfg)  # fmt: skip
            seconds = time.perf_counter() - t0
    finally:
        host.terminate()
        host.join(10)
    counts = rep.counts()
    return {
        "summary": {
            "images": n,
            "ok": counts.get("ok", 0),
            "seconds": round(seconds, 2),
            "images_per_second": round(n / seconds, 1),
            "concurrency": cfg.concurrency,
            "peak_rss_mib": round(peak_rss_mib(), 1),
        },
        "counts": counts,
        "targets": {"images_per_second": ">= 200"},
        "host": "threaded HTTP/1.1 server in a separate process on 127.0.0.1, 600 distinct 256x192 JPEGs",
    }
