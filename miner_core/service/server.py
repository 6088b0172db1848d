"""Running the app under uvicorn: in the foreground (``shapeminer serve``) or in a background thread on
loopback (the browser tests and the load bench)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import uvicorn
from fastapi import FastAPI

APP_FACTORY = "miner_core.service.app:create_app"


def serve(app: FastAPI | None, host: str, port: int, log_level: str = "info", workers: int = 1) -> None:
    """Serve on ``host:port`` until interrupted: ``app`` in this process (``workers`` 1), or ``workers``
    uvicorn worker processes, each building the app from the environment's settings (``create_app()``), so
    that requests are not serialised by one interpreter's lock."""
    common: dict[str, Any] = {"host": host, "port": port, "log_level": log_level, "proxy_headers": False,
                              "server_header": False}  # fmt: skip
    if workers > 1:
        uvicorn.run(APP_FACTORY, factory=True, workers=workers, **common)
    else:
        uvicorn.run(app if app is not None else APP_FACTORY, factory=app is None, **common)


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nothing listens on at the moment (the OS's pick)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


@contextmanager
def serving(app: FastAPI, host: str = "127.0.0.1", port: int = 0, timeout: float = 30.0) -> Iterator[str]:
    """Serve ``app`` in a daemon thread for the duration of the block; yields its base URL."""
    port = port or free_port(host)
    server = uvicorn.Server(
        uvicorn.Config(app, host=host, port=port, log_level="warning", access_log=False, server_header=False)
    )
    thread = threading.Thread(target=server.run, name="shapeminer-serve", daemon=True)
    thread.start()
    t0 = time.monotonic()
    while not server.started:
        if not thread.is_alive() or time.monotonic() - t0 > timeout:
            raise RuntimeError(f"the service did not start on {host}:{port}")
        time.sleep(0.02)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout)
