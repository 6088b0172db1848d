"""The one HTTP JSON client of the prompt sources (Openverse, Wikimedia Commons, clip-retrieval).

Contract of :func:`request_json`:

- one ``httpx`` client per search (:func:`api_client`): ``trust_env=False`` (no proxy or netrc from the
  environment), a timeout, no redirects followed (a 3xx is an error naming where it points), and a
  User-Agent with the operator's contact, ``ShapeMiner/<version> (+<contact>) httpx/<version>`` (the
  form Wikimedia's User-Agent policy asks for);
- retries follow the shared policy of :mod:`~miner_core.acquire.retry` (:attr:`HttpPolicy.retry`): a 429,
  a 5xx, a transport error (refused, reset, timeout) or an answer that is not JSON is retried with
  exponential backoff (``backoff * 2**attempt``), ``retries`` times; a 429 or 5xx with ``Retry-After`` --
  seconds or an HTTP date -- waits what it asks, when that is at most ``max_wait`` seconds; a longer wait
  (a daily quota spent) fails at once, naming the wait asked; with a ``deadline``, a wait that would pass
  it fails at once too;
- any other status is not retried: :class:`SourceError` with the status and the start of the answer;
- every request first passes the source's :class:`RateLimiter` (a minimum interval between the requests
  to one service, whatever the thread).

Messages name the endpoint with its credentials masked (:func:`~miner_core.settings.mask_url_credentials`),
never the query parameters. Callers check the shape of the JSON they get and raise :func:`shape_error`.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import httpx

from miner_core import __version__
from miner_core.acquire.retry import Clock, Retrier, RetryGiveUp, RetryPolicy, retryable_status
from miner_core.acquire.retry import retry_after as retry_after  # re-exported: its historical home
from miner_core.errors import ShapeMinerError
from miner_core.settings import mask_url_credentials


class SourceError(ShapeMinerError):
    """A source service failed (not configured, unreachable, HTTP error, not JSON, wrong shape)."""


@dataclass(frozen=True)
class HttpPolicy:
    """Timeouts and retries of one source's requests: ``timeout`` per request; ``retries`` after the first
    attempt, ``backoff * 2**attempt`` seconds apart; ``max_wait`` the longest Retry-After honoured (a longer
    one fails at once); ``deadline`` (seconds from the first attempt, None: none) past which no retry starts."""

    timeout: float = 30.0
    retries: int = 3
    backoff: float = 1.0
    max_wait: float = 60.0
    deadline: float | None = None

    @property
    def retry(self) -> RetryPolicy:
        """This policy as the shared :class:`~miner_core.acquire.retry.RetryPolicy`."""
        return RetryPolicy(attempts=self.retries + 1, backoff=self.backoff, factor=2.0, max_retry_after=self.max_wait,
                           deadline=self.deadline)  # fmt: skip


PROBE_POLICY = HttpPolicy(timeout=15.0, retries=0)  # a probe is one request, answered at once


class RateLimiter:
    """At least ``interval()`` seconds between the starts of two requests through this limiter (a lock and
    the monotonic clock; threads queue on the lock). ``interval`` is read at each request, so a module
    constant behind it can be changed at run time."""

    def __init__(self, interval: Callable[[], float]) -> None:
        self._interval = interval
        self._lock = threading.Lock()
        self._last: float | None = None

    def wait(self) -> float:
        """Sleep until the interval since the previous request has passed; returns the seconds slept."""
        with self._lock:
            slept = 0.0
            if self._last is not None:
                slept = max(0.0, self._interval() - (time.monotonic() - self._last))
                if slept > 0:
                    time.sleep(slept)
            self._last = time.monotonic()
            return slept


def user_agent(contact: str) -> str:
    """The User-Agent of API requests: client, version, contact, library."""
    return f"ShapeMiner/{__version__} (+{contact}) httpx/{httpx.__version__}"


def api_client(contact: str, timeout: float) -> httpx.Client:
    """An httpx client for a service's API (environment proxies ignored, redirects not followed)."""
    headers = {"User-Agent": user_agent(contact), "Accept": "application/json"}
    return httpx.Client(timeout=timeout, trust_env=False, headers=headers, follow_redirects=False)


def where(url: str) -> str:
    """``url`` as messages show it (credentials masked)."""
    return mask_url_credentials(url)


def shape_error(url: str, problem: str) -> SourceError:
    """The error of an answer that is JSON of the wrong shape."""
    return SourceError(f"{where(url)}: unexpected answer ({problem})")


def _snippet(r: httpx.Response, n: int = 160) -> str:
    text = " ".join(r.text[:n].split())
    return mask_url_credentials(text)


def request_json(
    client: httpx.Client,
    method: str,
    url: str,
    *,
    params: Mapping[str, str | int] | None = None,
    body: Any = None,
    policy: HttpPolicy | None = None,
    limiter: RateLimiter | None = None,
    clock: Clock | None = None,
) -> Any:
    """The JSON answer of ``method url`` (see the module docstring); SourceError naming ``url`` otherwise.
    ``clock`` is the time retries wait on (the real one by default)."""
    policy = policy or HttpPolicy()
    retrier = Retrier(policy.retry, clock)
    for attempt in retrier.attempts:
        if limiter is not None:
            limiter.wait()
        status: int | None = None
        asked: str | None = None
        try:
            r = client.request(method, url, params=params, json=body)
        except httpx.TimeoutException as e:
            last = f"timed out ({type(e).__name__})"
        except httpx.TransportError as e:
            last = f"unreachable ({type(e).__name__}: {mask_url_credentials(str(e))})"
        else:
            status = r.status_code
            if retryable_status(status):
                last = f"HTTP {status}" + (" (rate limited)" if status == 429 else f" ({_snippet(r, 80)})")
                asked = r.headers.get("Retry-After")
            elif 300 <= status < 400:
                raise SourceError(
                    f"{where(url)}: HTTP {status}, redirected to {where(r.headers.get('Location', '?'))} "
                    "(set the endpoint to that address)"
                )
            elif status != 200:
                raise SourceError(f"{where(url)}: HTTP {status} ({_snippet(r)})")
            else:
                try:
                    return r.json()
                except ValueError:
                    last = f"answer is not JSON ({_snippet(r, 80)!r})"
        try:
            retrier.wait(attempt, url=url, problem=last, status=status, retry_after_header=asked)
        except RetryGiveUp as e:
            raise SourceError(str(e)) from None
    raise AssertionError("unreachable: the retrier gives up on the last attempt")  # pragma: no cover
