"""Keeping filesystem paths out of responses: images are named by file name (or URL), messages scrubbed.

The catalogue records where a folder run's images came from as absolute paths, and error messages may
quote paths; a client needs neither. Store keys (``meshes/3f/3f9a....glb``) are not paths and stay.
"""

from __future__ import annotations

import re
from typing import Any
from urllib.parse import urlsplit, urlunsplit

# an absolute POSIX path not preceded by a word character, ':' or '/' (so URLs are left alone)
_ABS_PATH = re.compile(r"(?<![\w:/.~-])/(?:[^\s/'\"()<>,;:]+/)*([^\s/'\"()<>,;:]+)")


def public_source(source: str | None) -> str | None:
    """The name a client sees for an image source: an http(s) URL without its query, else the file name."""
    if source is None:
        return None
    if source.startswith(("http://", "https://")):
        u = urlsplit(source)
        return urlunsplit((u.scheme, u.hostname or "", u.path, "", ""))
    return source.replace("\\", "/").rstrip("/").rsplit("/", 1)[-1]


def scrub_text(text: str) -> str:
    """``text`` with every absolute path replaced by its last component."""
    return _ABS_PATH.sub(lambda m: m.group(1), text)


def scrub(value: Any) -> Any:
    """``value`` (JSON-like) with :func:`scrub_text` applied to every string, keys included."""
    if isinstance(value, str):
        return scrub_text(value)
    if isinstance(value, dict):
        return {scrub_text(str(k)): scrub(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [scrub(v) for v in value]
    return value
