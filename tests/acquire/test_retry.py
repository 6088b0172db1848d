"""The one retry policy of the acquisition's HTTP requests (miner_core.acquire.retry), on its own and through
both of its callers against loopback servers: the image fetch (acquire.fetch) and the JSON APIs
(acquire.http_json). Waits are read from an injected clock that sleeps in no time, so they are asserted
as numbers."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta

import pytest

from miner_core.acquire import http_json, retry
from miner_core.acquire.fetch import FetchConfig, fetch, guarded_client
from miner_core.acquire.guard import HostGuard
from miner_core.acquire.http_json import PROBE_POLICY, HttpPolicy, SourceError, api_client, request_json
from miner_core.acquire.retry import Clock, Retrier, RetryGiveUp, RetryPolicy, next_wait, retry_after
from tests.acquire.hosts import FakeApi, Reply, Seen, image_bytes, serve

NOON = datetime(2025, 1, 1, 12, 0, 0, tzinfo=UTC)
IN_5_S = "Wed, 01 Jan 2025 12:00:05 GMT"  # an HTTP date 5 s after NOON
URL = "https://ops:hunter2@api.example/v1/images/"


@dataclass
class FakeClock:
    """Monotonic and wall-clock time that only move when slept on; records every sleep."""

    t: float = 100.0
    sleeps: list[float] = field(default_factory=list)

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.t += seconds

    def monotonic(self) -> float:
        return self.t

    def now(self) -> datetime:
        return NOON + timedelta(seconds=self.t - 100.0)

    def clock(self) -> Clock:
        return Clock(sleep=self.sleep, monotonic=self.monotonic, now=self.now)


class Images(FakeApi):
    """An image host: the scripted faults first, then a JPEG."""

    jpeg = image_bytes("JPEG", seed=21)

    def answer(self, req: Seen) -> Reply:
        return Reply(200, self.jpeg, {"Content-Type": "image/jpeg"})


class Json(FakeApi):
    """A JSON API: the scripted faults first, then ``{"ok": true}``."""

    def answer(self, req: Seen) -> Reply:
        return Reply(200, {"ok": True})


@dataclass(frozen=True)
class Outcome:
    """What a request through one of the two callers came to."""

    ok: bool
    error: str | None
    requests: int
    url: str


def via_fetch(faults: list[Reply], clock: FakeClock, retries: int = 3, backoff: float = 0.5, cap: float = 10.0,
              deadline: float = 30.0) -> Outcome:  # fmt: skip
    """GET an image through acquire.fetch (the downloader's path): FetchConfig's fields are the policy."""
    api = Images(faults)
    cfg = FetchConfig(retries=retries, backoff=backoff, max_retry_wait=cap, total_timeout=deadline)
    with serve(api.handler()) as base:
        guard = HostGuard([f"127.0.0.1:{base.rsplit(':', 1)[1]}"])
        with guarded_client(guard) as client:
            got = fetch(client, base + "/x.jpg", guard, cfg, clock=clock.clock())
    assert got.status == "ok" or got.data is None
    return Outcome(got.status == "ok", got.reason, len(api.requests), base + "/x.jpg")


def via_json(faults: list[Reply], clock: FakeClock, retries: int = 3, backoff: float = 0.5, cap: float = 10.0,
             deadline: float | None = None) -> Outcome:  # fmt: skip
    """GET JSON through acquire.http_json (the prompt sources' path): HttpPolicy's fields are the policy."""
    api = Json(faults)
    policy = HttpPolicy(timeout=5.0, retries=retries, backoff=backoff, max_wait=cap, deadline=deadline)
    with serve(api.handler()) as base, api_client("ops@shapes.example", 5.0) as client:
        try:
            assert request_json(client, "GET", base + "/v1/images/", policy=policy, clock=clock.clock()) == {"ok": True}
            error = None
        except SourceError as e:
            error = str(e)
    return Outcome(error is None, error, len(api.requests), base + "/v1/images/")


Call = Callable[..., Outcome]
BOTH_PATHS = pytest.mark.parametrize("call", [via_fetch, via_json], ids=["image-fetch", "json-api"])


# -- the policy on its own -------------------------------------------------------------------------------------


class TestPolicy:
    def test_backoff_grows_exponentially_then_the_attempts_run_out(self) -> None:
        p = RetryPolicy(attempts=5, backoff=0.5)
        assert [next_wait(p, a, url=URL, problem="HTTP 503", status=503) for a in range(4)] == [0.5, 1.0, 2.0, 4.0]
        with pytest.raises(RetryGiveUp, match=r"the service failed after 5 attempts \(HTTP 503\)") as e:
            next_wait(p, 4, url=URL, problem="HTTP 503", status=503)
        assert e.value.kind == "exhausted" and e.value.attempts == 5
        tripled = RetryPolicy(attempts=4, backoff=1.0, factor=3.0)
        assert [tripled.backoff_wait(a) for a in range(3)] == [1.0, 3.0, 9.0]

    def test_retry_after_in_seconds_or_as_an_http_date_on_429_and_5xx(self) -> None:
        p = RetryPolicy(attempts=3, backoff=0.5, max_retry_after=60.0)
        for status in (429, 500, 503):
            assert next_wait(p, 0, url=URL, problem="x", status=status, retry_after_header="7") == 7.0
            assert next_wait(p, 1, url=URL, problem="x", status=status, retry_after_header=IN_5_S, now=NOON) == 5.0
        past = "Wed, 01 Jan 2025 11:59:00 GMT"
        assert next_wait(p, 0, url=URL, problem="x", status=429, retry_after_header=past, now=NOON) == 0.0

    def test_retry_after_counts_only_on_429_and_5xx_and_when_readable(self) -> None:
        p = RetryPolicy(attempts=3, backoff=0.5)
        assert next_wait(p, 1, url=URL, problem="timeout", status=None, retry_after_header="7") == 1.0
        assert next_wait(p, 1, url=URL, problem="x", status=429, retry_after_header="soon") == 1.0
        assert next_wait(p, 1, url=URL, problem="x", status=429, retry_after_header=None) == 1.0

    def test_a_retry_after_above_the_cap_gives_up_at_once_naming_the_url(self) -> None:
        p = RetryPolicy(attempts=10, max_retry_after=60.0)
        assert next_wait(p, 0, url=URL, problem="x", status=429, retry_after_header="60") == 60.0  # the cap itself
        with pytest.raises(RetryGiveUp) as e:
            next_wait(p, 0, url=URL, problem="HTTP 429 (rate limited)", status=429, retry_after_header="3600")
        assert e.value.kind == "retry-after" and e.value.wait == 3600.0 and e.value.attempts == 1
        assert str(e.value) == (
            "https://ops:***@api.example/v1/images/: HTTP 429 (rate limited); the service asks to wait 3600 s "
            "(Retry-After), more than the 60 s this client waits: try again later"
        )  # the URL named, its password masked
        with pytest.raises(RetryGiveUp, match="asks to wait 3600 s"):  # as an HTTP date too
            next_wait(p, 0, url=URL, problem="HTTP 503", status=503, retry_after_header="Wed, 01 Jan 2025 13:00:00 GMT",
                      now=NOON)  # fmt: skip

    def test_a_wait_that_would_pass_the_deadline_gives_up(self) -> None:
        p = RetryPolicy(attempts=10, backoff=1.0, deadline=10.0)
        assert next_wait(p, 2, url=URL, problem="HTTP 503", status=503, elapsed=6.0) == 4.0  # ends at 10: in time
        with pytest.raises(RetryGiveUp) as e:
            next_wait(p, 2, url=URL, problem="HTTP 503", status=503, elapsed=6.5)
        assert e.value.kind == "deadline" and e.value.wait == 4.0
        assert str(e.value) == (
            "https://ops:***@api.example/v1/images/: HTTP 503; waiting 4 s more would pass the 10 s deadline "
            "(gave up after 3 attempts)"
        )
        with pytest.raises(RetryGiveUp, match="deadline"):  # a Retry-After under the cap, but past the deadline
            next_wait(p, 0, url=URL, problem="HTTP 429", status=429, retry_after_header="30", elapsed=0.0)

    def test_retrier_waits_on_its_clock(self) -> None:
        fake = FakeClock()
        r = Retrier(RetryPolicy(attempts=4, backoff=0.5, deadline=5.0), fake.clock())
        assert list(r.attempts) == [0, 1, 2, 3]
        assert r.wait(0, url=URL, problem="HTTP 503", status=503) == 0.5
        assert (
            r.wait(1, url=URL, problem="HTTP 429", status=429, retry_after_header=IN_5_S) == 4.5
        )  # read at 12:00:00.5
        assert fake.sleeps == [0.5, 4.5] and r.elapsed() == 5.0 and r.remaining() == 0.0
        assert Retrier(RetryPolicy()).remaining() == float("inf")

    def test_the_existing_config_fields_are_the_policy(self) -> None:
        assert FetchConfig().retry == RetryPolicy(attempts=4, backoff=0.5, max_retry_after=10.0, deadline=30.0)
        cfg = FetchConfig(retries=0, backoff=0.1, max_retry_wait=3.0, total_timeout=4.0)
        assert cfg.retry == RetryPolicy(attempts=1, backoff=0.1, max_retry_after=3.0, deadline=4.0)
        assert HttpPolicy().retry == RetryPolicy(attempts=4, backoff=1.0, max_retry_after=60.0, deadline=None)
        assert PROBE_POLICY.retry.attempts == 1
        assert http_json.retry_after is retry.retry_after is retry_after  # one parser, still importable from both

    def test_a_policy_without_attempts_is_refused(self) -> None:
        with pytest.raises(ValueError, match="attempts"):
            RetryPolicy(attempts=0)
        with pytest.raises(ValueError, match="factor"):
            RetryPolicy(factor=0.5)


# -- the same policy through the image fetch and the JSON client ------------------------------------------------


@BOTH_PATHS
class TestBothPaths:
    @pytest.mark.parametrize("status", [429, 503])
    @pytest.mark.parametrize(("header", "wait"), [("7", 7.0), ("0.25", 0.25), (IN_5_S, 5.0)],
                             ids=["seconds", "fraction", "http-date"])  # fmt: skip
    def test_retry_after_is_honoured(self, call: Call, status: int, header: str, wait: float) -> None:
        fake = FakeClock()
        out = call([Reply(status, b"slow down", {"Retry-After": header})], fake, backoff=0.01)
        assert out.ok and out.requests == 2, out
        assert fake.sleeps == [wait]  # what the service asked, not the 0.01 s backoff

    @pytest.mark.parametrize("header", ["3600", "Wed, 01 Jan 2025 13:00:00 GMT"], ids=["seconds", "http-date"])
    def test_a_retry_after_above_the_cap_fails_at_once_naming_the_url(self, call: Call, header: str) -> None:
        fake = FakeClock()
        out = call([Reply(429, b"quota spent", {"Retry-After": header})], fake, cap=10.0)
        assert not out.ok and out.requests == 1 and fake.sleeps == [], out
        assert out.error is not None and out.error.startswith(out.url + ": HTTP 429")
        assert "asks to wait 3600 s (Retry-After), more than the 10 s this client waits" in out.error

    def test_backoff_grows(self, call: Call) -> None:
        fake = FakeClock()
        out = call([Reply(503, b"busy")] * 3, fake, retries=3, backoff=0.5)
        assert out.ok and out.requests == 4, out
        assert fake.sleeps == [0.5, 1.0, 2.0]

    def test_attempts_run_out(self, call: Call) -> None:
        fake = FakeClock()
        out = call([Reply(503, b"busy")] * 4, fake, retries=3, backoff=0.5)
        assert not out.ok and out.requests == 4 and fake.sleeps == [0.5, 1.0, 2.0], out
        assert out.error is not None
        expected = (
            "HTTP 503 after 4 attempts" if call is via_fetch else f"{out.url}: the service failed after 4 attempts"
        )
        assert expected in out.error

    def test_a_wait_past_the_deadline_gives_up(self, call: Call) -> None:
        fake = FakeClock()
        out = call([Reply(503, b"busy")] * 10, fake, retries=9, backoff=1.0, deadline=6.0)
        assert not out.ok and out.requests == 3 and fake.sleeps == [1.0, 2.0], out  # 1 + 2 + 4 > 6
        assert out.error is not None and out.error.startswith(out.url + ": HTTP 503")
        assert "waiting 4 s more would pass the 6 s deadline (gave up after 3 attempts)" in out.error
        fake = FakeClock()
        out = call([Reply(429, b"later", {"Retry-After": "8"})], fake, cap=10.0, deadline=6.0)
        assert not out.ok and out.requests == 1 and fake.sleeps == [], out  # under the cap, past the deadline
        assert out.error is not None and "would pass the 6 s deadline" in out.error
