"""Fetching one URL safely: guarded redirects, timeouts, retries, a streaming byte limit, opt-out headers.

Every hop (the URL and each redirect target) passes :class:`~miner_core.acquire.guard.HostGuard` before
it is contacted; redirects are followed by hand up to ``max_redirects`` (a loop is refused when a URL
repeats). 429 and 5xx answers are retried with exponential backoff, honouring ``Retry-After`` (seconds or
an HTTP date, capped at ``max_retry_wait``). The body is streamed: more than ``max_bytes`` or longer than
``total_timeout`` seconds fails it. ``X-Robots-Tag`` with ``noai`` or ``noimageai`` skips the image; the
content type must be an image type (or ``application/octet-stream``, left to the magic-byte check).
"""

from __future__ import annotations

import email.utils
import time
from dataclasses import dataclass
from urllib.parse import urljoin

import httpx

from miner_core.acquire.guard import Blocked, HostGuard


@dataclass(frozen=True)
class FetchConfig:
    """Limits of one fetch (seconds, bytes)."""

    connect_timeout: float = 5.0
    read_timeout: float = 10.0
    total_timeout: float = 30.0
    max_bytes: int = 20 * 1024 * 1024
    max_redirects: int = 5
    retries: int = 3
    backoff: float = 0.5
    max_retry_wait: float = 10.0


@dataclass(frozen=True)
class Fetched:
    """Outcome of a fetch: ``status`` is ok, skipped or failed; ``data`` the body when ok."""

    status: str
    reason: str | None = None
    data: bytes | None = None
    final_url: str | None = None
    content_type: str | None = None


class _Fail(Exception):
    def __init__(self, status: str, reason: str) -> None:
        super().__init__(reason)
        self.status, self.reason = status, reason


def _retry_after(value: str | None, default: float) -> float:
    if not value:
        return default
    try:
        return max(0.0, float(value))
    except ValueError:
        when = email.utils.parsedate_to_datetime(value)
        return max(0.0, when.timestamp() - time.time()) if when is not None else default


def _opted_out(headers: httpx.Headers) -> bool:
    tags = ",".join(headers.get_list("x-robots-tag")).lower().replace(" ", "")
    return any(t in ("noai", "noimageai") or t.endswith(":noai") or t.endswith(":noimageai") for t in tags.split(","))


def fetch(client: httpx.Client, url: str, guard: HostGuard, cfg: FetchConfig | None = None) -> Fetched:
    """Fetch ``url`` (see the module docstring); never raises for a bad URL or host."""
    cfg = cfg or FetchConfig()
    deadline = time.monotonic() + cfg.total_timeout
    try:
        return _fetch(client, url, guard, cfg, deadline)
    except _Fail as f:
        return Fetched(f.status, f.reason)
    except Blocked as b:
        return Fetched("skipped", f"blocked: {b}")


def _fetch(client: httpx.Client, url: str, guard: HostGuard, cfg: FetchConfig, deadline: float) -> Fetched:
    seen = {url}
    current = url
    for _hop in range(cfg.max_redirects + 1):
        guard.check(current)
        resp_status, headers, body = _get_with_retries(client, current, cfg, deadline)
        if resp_status in (301, 302, 303, 307, 308):
            loc = headers.get("location")
            if not loc:
                raise _Fail("failed", f"HTTP {resp_status} without a Location")
            nxt = urljoin(current, loc)
            if nxt in seen:
                raise _Fail("failed", f"redirect loop at {nxt}")
            seen.add(nxt)
            current = nxt
            continue
        if resp_status != 200:
            raise _Fail("failed", f"HTTP {resp_status}")
        assert body is not None
        ctype = headers.get("content-type", "").split(";")[0].strip().lower()
        if _opted_out(headers):
            return Fetched("skipped", "opted out of AI use (X-Robots-Tag noai/noimageai)", final_url=current)
        if not (ctype.startswith("image/") or ctype in ("application/octet-stream", "")):
            return Fetched("failed", f"content type {ctype!r} is not an image", final_url=current)
        return Fetched("ok", None, body, current, ctype)
    raise _Fail("failed", f"more than {cfg.max_redirects} redirects")


def _get_with_retries(
    client: httpx.Client, url: str, cfg: FetchConfig, deadline: float
) -> tuple[int, httpx.Headers, bytes | None]:
    for attempt in range(cfg.retries + 1):
        left = deadline - time.monotonic()
        if left <= 0:
            raise _Fail("failed", f"total timeout ({cfg.total_timeout:g} s)")
        timeout = httpx.Timeout(
            connect=min(cfg.connect_timeout, left), read=min(cfg.read_timeout, left), write=5.0, pool=left
        )
        try:
            with client.stream("GET", url, timeout=timeout, follow_redirects=False) as r:
                if r.status_code == 429 or r.status_code >= 500:
                    wait = _retry_after(r.headers.get("retry-after"), cfg.backoff * 2**attempt)
                    if attempt == cfg.retries or time.monotonic() + min(wait, cfg.max_retry_wait) > deadline:
                        raise _Fail("failed", f"HTTP {r.status_code} after {attempt + 1} attempts")
                    time.sleep(min(wait, cfg.max_retry_wait))
                    continue
                if r.status_code != 200:
                    return r.status_code, r.headers, None
                declared = r.headers.get("content-length")
                if declared and declared.isdigit() and int(declared) > cfg.max_bytes:
                    raise _Fail("failed", f"too large: Content-Length {declared} > {cfg.max_bytes} bytes")
                chunks, size = [], 0
                for chunk in r.iter_bytes(65536):
                    size += len(chunk)
                    if size > cfg.max_bytes:
                        raise _Fail("failed", f"too large: more than {cfg.max_bytes} bytes")
                    if time.monotonic() > deadline:
                        raise _Fail("failed", f"total timeout ({cfg.total_timeout:g} s) while reading")
                    chunks.append(chunk)
                return 200, r.headers, b"".join(chunks)
        except httpx.TimeoutException as e:
            if attempt == cfg.retries:
                raise _Fail("failed", f"timeout ({type(e).__name__})") from None
        except httpx.TransportError as e:
            if attempt == cfg.retries:
                raise _Fail("failed", f"connection failed ({type(e).__name__}: {e})") from None
        time.sleep(min(cfg.backoff * 2**attempt, max(0.0, deadline - time.monotonic())))
    raise _Fail("failed", "retries exhausted")
