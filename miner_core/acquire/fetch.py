"""Fetching one URL safely: guarded redirects, timeouts, retries, a streaming byte limit, opt-out headers.

Every hop (the URL and each redirect target) passes :class:`~miner_core.acquire.guard.HostGuard` before
it is contacted; redirects are followed by hand up to ``max_redirects`` (a loop is refused when a URL
repeats). Retries follow the shared policy of :mod:`~miner_core.acquire.retry` (:attr:`FetchConfig.retry`):
429 and 5xx answers and transport errors are retried ``retries`` times with exponential backoff
(``backoff * 2**attempt``); a 429 or 5xx with ``Retry-After`` (seconds or an HTTP date) waits what it asks
when that is at most ``max_retry_wait`` seconds, and fails at once (the reason naming the URL and the wait
asked) when it asks for more; a wait that would pass ``total_timeout`` fails at once too. The body is
streamed: more than ``max_bytes`` or longer than ``total_timeout`` seconds fails it. ``X-Robots-Tag``
with ``noai`` or ``noimageai`` skips the image; the content type must be an image type (or
``application/octet-stream``, left to the magic-byte check).

Connections: :func:`guarded_client` builds the ``httpx.Client`` to fetch with; its transport
(:class:`GuardedTransport`) connects through :class:`~miner_core.acquire.guard.PinnedBackend`, so a
connection only ever goes to an address the guard vetted at connection time (no DNS rebinding between the
check and the connection). A client built otherwise still has every hop checked, but not pinned.

Reasons: a recorded reason names no internal address and carries no socket error (``blocked: host
resolves to a non-public address``, ``timeout``, ``connection failed``); the detail goes to the
``shapeminer.acquire`` log (INFO for blocked URLs, DEBUG for network errors).
"""

from __future__ import annotations

import logging
import ssl
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from urllib.parse import urljoin

import httpcore
import httpx

from miner_core.acquire.guard import Blocked, HostGuard, PinnedBackend, Unresolved
from miner_core.acquire.retry import Clock, Retrier, RetryGiveUp, RetryPolicy, retryable_status

log = logging.getLogger("shapeminer.acquire")


@dataclass(frozen=True)
class FetchConfig:
    """Limits of one fetch (seconds, bytes): ``retries`` after the first attempt, ``backoff * 2**attempt``
    seconds apart; ``max_retry_wait`` the longest Retry-After honoured; ``total_timeout`` the whole fetch's
    deadline (redirects and retries included)."""

    connect_timeout: float = 5.0
    read_timeout: float = 10.0
    total_timeout: float = 30.0
    max_bytes: int = 20 * 1024 * 1024
    max_redirects: int = 5
    retries: int = 3
    backoff: float = 0.5
    max_retry_wait: float = 10.0

    @property
    def retry(self) -> RetryPolicy:
        """The retries of one fetch as the shared :class:`~miner_core.acquire.retry.RetryPolicy`."""
        return RetryPolicy(attempts=self.retries + 1, backoff=self.backoff, factor=2.0,
                           max_retry_after=self.max_retry_wait, deadline=self.total_timeout)  # fmt: skip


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


def _opted_out(headers: httpx.Headers) -> bool:
    tags = ",".join(headers.get_list("x-robots-tag")).lower().replace(" ", "")
    return any(t in ("noai", "noimageai") or t.endswith(":noai") or t.endswith(":noimageai") for t in tags.split(","))


def fetch(
    client: httpx.Client, url: str, guard: HostGuard, cfg: FetchConfig | None = None, *, clock: Clock | None = None
) -> Fetched:
    """Fetch ``url`` (see the module docstring); never raises for a bad URL or host. ``clock`` is the time
    retries wait on and the deadline is read from (the real one by default)."""
    cfg = cfg or FetchConfig()
    retrier = Retrier(cfg.retry, clock)
    try:
        return _fetch(client, url, guard, cfg, retrier)
    except _Fail as f:
        return Fetched(f.status, f.reason)
    except Unresolved as b:  # DNS may be down for a while: a rerun tries it again
        log.info("unresolved %s: %s", url, b.detail)
        return Fetched("failed", str(b))
    except Blocked as b:
        log.info("blocked %s: %s", url, b.detail)
        return Fetched("skipped", f"blocked: {b}")


def _fetch(client: httpx.Client, url: str, guard: HostGuard, cfg: FetchConfig, retrier: Retrier) -> Fetched:
    seen = {url}
    current = url
    for _hop in range(cfg.max_redirects + 1):
        guard.check(current)
        resp_status, headers, body = _get_with_retries(client, current, cfg, retrier)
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
    client: httpx.Client, url: str, cfg: FetchConfig, retrier: Retrier
) -> tuple[int, httpx.Headers, bytes | None]:
    """One hop: the status, headers and (on a 200) the body of ``GET url``, retried under ``retrier``.
    Recorded reasons: ``HTTP 503 after 4 attempts``, ``timeout``, ``connection failed`` when the attempts
    run out; the retrier's message (naming the URL) when a Retry-After or the deadline ends the retries."""
    for attempt in retrier.attempts:
        left = retrier.remaining()  # FetchConfig.retry's deadline is total_timeout
        if left <= 0:
            raise _Fail("failed", f"total timeout ({cfg.total_timeout:g} s)")
        timeout = httpx.Timeout(
            connect=min(cfg.connect_timeout, left), read=min(cfg.read_timeout, left), write=5.0, pool=left
        )
        status: int | None = None
        asked: str | None = None
        try:
            with client.stream("GET", url, timeout=timeout, follow_redirects=False) as r:
                if retryable_status(r.status_code):
                    status, asked = r.status_code, r.headers.get("retry-after")
                    problem = f"HTTP {status}"
                    short = f"HTTP {status} after {attempt + 1} attempts"
                elif r.status_code != 200:
                    return r.status_code, r.headers, None
                else:
                    declared = r.headers.get("content-length")
                    if declared and declared.isdigit() and int(declared) > cfg.max_bytes:
                        raise _Fail("failed", f"too large: Content-Length {declared} > {cfg.max_bytes} bytes")
                    chunks, size = [], 0
                    for chunk in r.iter_bytes(65536):
                        size += len(chunk)
                        if size > cfg.max_bytes:
                            raise _Fail("failed", f"too large: more than {cfg.max_bytes} bytes")
                        if retrier.remaining() < 0:
                            raise _Fail("failed", f"total timeout ({cfg.total_timeout:g} s) while reading")
                        chunks.append(chunk)
                    return 200, r.headers, b"".join(chunks)
        except httpx.TimeoutException as e:
            log.debug("%s: attempt %d: %s: %s", url, attempt + 1, type(e).__name__, e)
            problem = short = "timeout"
        except httpx.TransportError as e:
            log.debug("%s: attempt %d: %s: %s", url, attempt + 1, type(e).__name__, e)
            problem = short = "connection failed"
        try:
            retrier.wait(attempt, url=url, problem=problem, status=status, retry_after_header=asked)
        except RetryGiveUp as g:
            raise _Fail("failed", short if g.kind == "exhausted" or status is None else str(g)) from None
    raise _Fail("failed", "retries exhausted")  # pragma: no cover (the retrier gives up on the last attempt)


@contextmanager
def _as_httpx_errors() -> Iterator[None]:
    """Raise an httpcore exception as its httpx namesake (``httpcore.ReadTimeout`` -> ``httpx.ReadTimeout``),
    the most specific one, as httpx's own transport does; anything else (:class:`Blocked`) as it is."""
    try:
        yield
    except Exception as e:
        for cls in type(e).__mro__:
            twin = getattr(httpx, cls.__name__, None) if cls.__module__.startswith("httpcore") else None
            if isinstance(twin, type) and issubclass(twin, httpx.TransportError):
                raise twin(str(e)) from e
        raise


class _Body(httpx.SyncByteStream):
    def __init__(self, response: httpcore.Response) -> None:
        self._response = response

    def __iter__(self) -> Iterator[bytes]:
        with _as_httpx_errors():
            yield from self._response.iter_stream()

    def close(self) -> None:
        with _as_httpx_errors():
            self._response.close()


class GuardedTransport(httpx.BaseTransport):
    """An httpx transport over an httpcore connection pool whose connections go through
    :class:`~miner_core.acquire.guard.PinnedBackend` (HTTP/1.1, no proxy, no environment settings).

    Args:
        guard: decides the addresses connected to (the allow-list included).
        limits: connection pool limits.
        ssl_context: TLS settings (certifi's CAs, verified, by default).
    """

    def __init__(
        self, guard: HostGuard, limits: httpx.Limits | None = None, ssl_context: ssl.SSLContext | None = None
    ) -> None:
        limits = limits or httpx.Limits()
        self._pool = httpcore.ConnectionPool(
            ssl_context=ssl_context or httpx.create_ssl_context(trust_env=False),
            max_connections=limits.max_connections,
            max_keepalive_connections=limits.max_keepalive_connections,
            keepalive_expiry=limits.keepalive_expiry,
            network_backend=PinnedBackend(guard),
        )

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        assert isinstance(request.stream, httpx.SyncByteStream)
        req = httpcore.Request(
            method=request.method,
            url=httpcore.URL(
                scheme=request.url.raw_scheme,
                host=request.url.raw_host,
                port=request.url.port,
                target=request.url.raw_path,
            ),
            headers=request.headers.raw,
            content=request.stream,
            extensions=request.extensions,
        )
        with _as_httpx_errors():
            resp = self._pool.handle_request(req)
        return httpx.Response(resp.status, headers=resp.headers, stream=_Body(resp), extensions=resp.extensions)

    def close(self) -> None:
        self._pool.close()


def guarded_client(
    guard: HostGuard,
    headers: Mapping[str, str] | None = None,
    limits: httpx.Limits | None = None,
    ssl_context: ssl.SSLContext | None = None,
) -> httpx.Client:
    """An ``httpx.Client`` for :func:`fetch` that connects only to addresses ``guard`` vets (pinned)."""
    return httpx.Client(headers=headers, transport=GuardedTransport(guard, limits, ssl_context), trust_env=False)
