"""The one retry policy of every HTTP request in :mod:`miner_core.acquire` (image downloads and JSON APIs).

A request is tried up to :attr:`RetryPolicy.attempts` times. After a failed attempt (a 429 or 5xx answer,
a transport error, an answer the caller cannot use) :func:`next_wait` decides what comes next:

- a 429 or 5xx answer with ``Retry-After`` (delta-seconds or an HTTP date, :func:`retry_after`) waits what
  it asks, when that is at most :attr:`RetryPolicy.max_retry_after` seconds; a longer wait (a daily quota
  spent) gives up at once, whatever attempts are left;
- anything else waits ``backoff * factor**attempt`` (exponential backoff, ``attempt`` counted from 0);
- no attempts left gives up;
- a wait that would end past the overall :attr:`RetryPolicy.deadline` (seconds since the first attempt)
  gives up at once rather than sleeping into it.

Giving up raises :class:`RetryGiveUp`, whose message names the URL (credentials masked) and why.
:class:`Retrier` applies a policy to one request with an injectable :class:`Clock` (sleep, monotonic time,
wall-clock time for HTTP dates), so tests can assert the waits without sleeping.
"""

from __future__ import annotations

import email.utils
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Literal

from miner_core.errors import ShapeMinerError
from miner_core.settings import mask_url_credentials

GiveUpKind = Literal["exhausted", "retry-after", "deadline"]


def retry_after(value: str | None, now: datetime | None = None) -> float | None:
    """Seconds a ``Retry-After`` header asks to wait (delta-seconds or an HTTP date); None when absent or
    unreadable; 0 for a date in the past."""
    if value is None or not value.strip():
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))  # delta-seconds (a fraction tolerated)
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when.tzinfo is None:
        when = when.replace(tzinfo=UTC)
    return max(0.0, (when - (now or datetime.now(UTC))).total_seconds())


def retryable_status(status: int) -> bool:
    """Whether an HTTP answer with ``status`` is worth another attempt (429 Too Many Requests and 5xx)."""
    return status == 429 or status >= 500


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long to retry one request.

    Attributes:
        attempts: attempts in all, the first included (1: never retried).
        backoff: seconds waited after the first failed attempt when no ``Retry-After`` says otherwise.
        factor: growth of that wait: after attempt ``n`` (from 0) it is ``backoff * factor**n``.
        max_retry_after: the longest ``Retry-After`` honoured (seconds); a longer one gives up at once.
        deadline: seconds from the first attempt after which no attempt starts (None: no deadline); a wait
            that would end past it gives up at once.
    """

    attempts: int = 4
    backoff: float = 0.5
    factor: float = 2.0
    max_retry_after: float = 60.0
    deadline: float | None = None

    def __post_init__(self) -> None:
        if self.attempts < 1:
            raise ValueError(f"attempts must be at least 1, not {self.attempts}")
        if self.backoff < 0 or self.factor < 1 or self.max_retry_after < 0:
            raise ValueError("backoff and max_retry_after must be >= 0 and factor >= 1")

    def backoff_wait(self, attempt: int) -> float:
        """The exponential backoff after attempt ``attempt`` (from 0) failed."""
        return self.backoff * self.factor**attempt


class RetryGiveUp(ShapeMinerError):
    """A request is not tried again: ``kind`` says why (``exhausted``: no attempts left; ``retry-after``: the
    service asks to wait longer than the policy's cap; ``deadline``: the next attempt would start past the
    deadline). The message names the URL (credentials masked), the last problem and the numbers."""

    def __init__(
        self,
        kind: GiveUpKind,
        url: str,
        problem: str,
        attempts: int,
        policy: RetryPolicy,
        wait: float | None = None,
    ) -> None:
        self.kind, self.url, self.problem, self.attempts, self.policy, self.wait = (
            kind, url, problem, attempts, policy, wait
        )  # fmt: skip
        where = mask_url_credentials(url)
        if kind == "retry-after":
            msg = (
                f"{where}: {problem}; the service asks to wait {wait:.0f} s (Retry-After), more than the "
                f"{policy.max_retry_after:.0f} s this client waits: try again later"
            )
        elif kind == "deadline":
            msg = (
                f"{where}: {problem}; waiting {wait:g} s more would pass the {policy.deadline:g} s deadline "
                f"(gave up after {attempts} attempt{'s' if attempts != 1 else ''})"
            )
        elif attempts == 1:
            msg = f"{where}: {problem}"
        else:
            msg = f"{where}: the service failed after {attempts} attempts ({problem})"
        super().__init__(msg)


def next_wait(
    policy: RetryPolicy,
    attempt: int,
    *,
    url: str,
    problem: str,
    status: int | None = None,
    retry_after_header: str | None = None,
    elapsed: float = 0.0,
    now: datetime | None = None,
) -> float:
    """Seconds to wait before trying ``url`` again after attempt ``attempt`` (from 0) failed with ``problem``
    (see the module docstring); raises :class:`RetryGiveUp` instead when it is not to be tried again.

    Args:
        status: the HTTP status answered, if any: ``Retry-After`` counts only on a 429 or 5xx.
        retry_after_header: the ``Retry-After`` header of that answer.
        elapsed: seconds since the first attempt started (for the deadline).
        now: the wall-clock time an HTTP-date ``Retry-After`` is read against (default: now).
    """
    asked = retry_after(retry_after_header, now) if status is not None and retryable_status(status) else None
    if asked is not None and asked > policy.max_retry_after:
        raise RetryGiveUp("retry-after", url, problem, attempt + 1, policy, asked)
    if attempt + 1 >= policy.attempts:
        raise RetryGiveUp("exhausted", url, problem, attempt + 1, policy)
    wait = asked if asked is not None else policy.backoff_wait(attempt)
    if policy.deadline is not None and elapsed + wait > policy.deadline:
        raise RetryGiveUp("deadline", url, problem, attempt + 1, policy, wait)
    return wait


def _utcnow() -> datetime:
    return datetime.now(UTC)


@dataclass(frozen=True)
class Clock:
    """The time a :class:`Retrier` reads and sleeps on (the real one by default; tests inject a fake)."""

    sleep: Callable[[float], None] = time.sleep
    monotonic: Callable[[], float] = time.monotonic
    now: Callable[[], datetime] = _utcnow


class Retrier:
    """One request under ``policy``: :meth:`wait` after each failed attempt sleeps what :func:`next_wait`
    decides (or raises :class:`RetryGiveUp`); the deadline counts from the construction of the retrier."""

    def __init__(self, policy: RetryPolicy, clock: Clock | None = None) -> None:
        self.policy = policy
        self.clock = clock or Clock()
        self.started = self.clock.monotonic()

    @property
    def attempts(self) -> range:
        """The attempt numbers, from 0."""
        return range(self.policy.attempts)

    def elapsed(self) -> float:
        return self.clock.monotonic() - self.started

    def remaining(self) -> float:
        """Seconds left before the deadline (infinite without one; negative once past it)."""
        return math.inf if self.policy.deadline is None else self.policy.deadline - self.elapsed()

    def wait(
        self,
        attempt: int,
        *,
        url: str,
        problem: str,
        status: int | None = None,
        retry_after_header: str | None = None,
    ) -> float:
        """Sleep before the attempt after ``attempt`` (see :func:`next_wait`); returns the seconds slept."""
        wait = next_wait(
            self.policy,
            attempt,
            url=url,
            problem=problem,
            status=status,
            retry_after_header=retry_after_header,
            elapsed=self.elapsed(),
            now=self.clock.now(),
        )
        if wait > 0:
            self.clock.sleep(wait)
        return wait
