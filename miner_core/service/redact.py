"""Keeping filesystem paths out of responses: images are named by file name (or URL), messages scrubbed.

The catalogue records where a folder run's images came from as absolute paths, and error messages may
quote paths; a client needs neither. Store keys (``meshes/3f/3f9a....glb``) are not paths and stay.

Why an image was not used is published as a category when the recorded reason could map the network
the miner runs in (which host names resolve, which private addresses refuse a connection and which time
out): :func:`public_reason`. The catalogue keeps the full reason for operators (the CLI, the database).
"""

from __future__ import annotations

import re
from typing import Any
from urllib.parse import urlsplit, urlunsplit

from miner_core.acquire import credit

# an absolute POSIX path not preceded by a word character, ':' or '/' (so URLs are left alone)
_ABS_PATH = re.compile(r"(?<![\w:/.~-])/(?:[^\s/'\"()<>,;:]+/)*([^\s/'\"()<>,;:]+)")


def public_source(source: str | None) -> str | None:
    """The name a client sees for an image source: an http(s) URL without its credentials, query and fragment
    (a signed URL's token) but with its host and port (an IPv6 host in brackets), else the file name."""
    if source is None:
        return None
    if source.startswith(("http://", "https://")):
        u = urlsplit(source)
        host = u.hostname or ""
        host = f"[{host}]" if ":" in host else host
        try:
            port = u.port
        except ValueError:  # a port out of range: the host alone
            port = None
        return urlunsplit((u.scheme, host if port is None else f"{host}:{port}", u.path, "", ""))
    return source.replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def plain_text(html_or_text: str | None, limit: int = 500) -> str | None:
    """A source's credit line as a page shows it: markup dropped (:func:`miner_core.acquire.credit.plain_text`),
    at most ``limit`` characters."""
    return credit.plain_text(html_or_text, limit)


def scrub_text(text: str) -> str:
    """``text`` with every absolute path replaced by its last component."""
    return _ABS_PATH.sub(lambda m: m.group(1), text)


# recorded reasons (miner_core.acquire) whose detail names hosts, addresses or network behaviour, by prefix
GUARD_BLOCKED = "blocked by the download guard"
NETWORK_ERROR = "network error"
_REASON_CATEGORIES: tuple[tuple[str, str], ...] = (
    ("blocked:", GUARD_BLOCKED),  # "blocked: 10.0.0.5 resolves to non-public address ...", "cannot resolve ..."
    ("connection failed", NETWORK_ERROR),  # "connection failed (ConnectError: [Errno 111] ...)"
    ("timeout", NETWORK_ERROR),  # "timeout (ConnectTimeout)"
    ("total timeout", NETWORK_ERROR),  # "total timeout (30 s)"
    ("redirect loop", "redirect loop"),  # "redirect loop at <URL>": the URL may be an internal one
)
# how many distinct reasons a run's summary lists; the rest are summed under OTHER_REASONS
MAX_REASONS = 50
OTHER_REASONS = "other reasons"


def public_reason(reason: str | None) -> str | None:
    """The reason a client sees for an image that was not used: a category for reasons whose detail would
    reveal network structure (:data:`_REASON_CATEGORIES`: any ``blocked: ...`` becomes ``blocked by the
    download guard``, connection failures and timeouts ``network error``), else the reason with paths
    scrubbed (:func:`scrub_text`)."""
    if reason is None:
        return None
    low = reason.lstrip().lower()
    for prefix, category in _REASON_CATEGORIES:
        if low.startswith(prefix):
            return category
    return scrub_text(reason)


def public_reason_counts(counts: dict[str, int], limit: int = MAX_REASONS) -> dict[str, int]:
    """``counts`` (recorded reason -> images) summed by :func:`public_reason`, the ``limit`` most frequent
    kept (ties by name) and the rest summed under :data:`OTHER_REASONS`."""
    merged: dict[str, int] = {}
    for reason, n in counts.items():
        key = public_reason(reason) or "unknown"
        merged[key] = merged.get(key, 0) + int(n)
    ranked = sorted(merged.items(), key=lambda kv: (-kv[1], kv[0]))
    out = dict(ranked[:limit])
    rest = sum(n for _, n in ranked[limit:])
    if rest:
        out[OTHER_REASONS] = out.get(OTHER_REASONS, 0) + rest
    return out


def scrub(value: Any) -> Any:
    """``value`` (JSON-like) with :func:`scrub_text` applied to every string, keys included."""
    if isinstance(value, str):
        return scrub_text(value)
    if isinstance(value, dict):
        return {scrub_text(str(k)): scrub(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [scrub(v) for v in value]
    return value
