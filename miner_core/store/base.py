"""The object-store interface, content-addressed keys and the registry by URL scheme.

Keys are derived from content only: ``<kind>/<sha256[:2]>/<sha256><suffix>`` (e.g.
``meshes/3f/3f9a....glb``), so a rerun writes nothing twice and no key comes from an untrusted name.
``kind`` and ``suffix`` are checked against a strict pattern, and every key a store is asked about is
validated (no ``..``, no absolute path, no backslash): a path-traversal attempt raises
:class:`~miner_core.errors.InputError`.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Callable, Iterator
from typing import Protocol

from miner_core.errors import InputError
from miner_core.registry import Registry

_KIND = re.compile(r"[a-z][a-z0-9_-]{0,30}")
_SUFFIX = re.compile(r"(\.[a-z0-9]{1,8})?")
_KEY = re.compile(r"[a-z][a-z0-9_-]{0,30}/[0-9a-f]{2}/[0-9a-f]{64}(\.[a-z0-9]{1,8})?")  # always fullmatch


def content_key(data: bytes, kind: str, suffix: str = "") -> str:
    """The content-addressed key of ``data`` (see the module docstring)."""
    if not _KIND.fullmatch(kind):
        raise InputError("object kind", f"{kind!r} is not a plain lower-case name")
    if not _SUFFIX.fullmatch(suffix):
        raise InputError("object suffix", f"{suffix!r} is not a short lower-case extension")
    digest = hashlib.sha256(data).hexdigest()
    return f"{kind}/{digest[:2]}/{digest}{suffix}"


def check_key(key: str) -> str:
    """``key`` when the whole of it has the shape of a content key (a full match: no trailing newline or
    other character after the suffix), else InputError (path traversal included)."""
    if _KEY.fullmatch(key) is None:
        raise InputError("object key", f"{key!r} is not a content-addressed key")
    return key


class Store(Protocol):
    """What the catalogue needs of an object store. Writes are atomic: an object is either absent or whole."""

    url: str

    def put(self, data: bytes, kind: str, suffix: str = "") -> str:
        """Store ``data`` under its content key (no-op when present); return the key."""
        ...

    def get(self, key: str) -> bytes:
        """The object's bytes; InputError naming the key when absent."""
        ...

    def exists(self, key: str) -> bool: ...

    def delete(self, key: str) -> None: ...

    def keys(self) -> Iterator[str]:
        """Every content key in the store."""
        ...


STORES: Registry[Callable[[str], Store]] = Registry("store scheme")
