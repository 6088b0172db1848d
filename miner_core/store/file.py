"""``file://PATH``: objects as files under a folder, written atomically (temporary file, fsync, rename)."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Iterator
from pathlib import Path

from miner_core.errors import InputError
from miner_core.store.base import STORES, Store, check_key, content_key


class FileStore:
    """Objects under ``root``; a key is a relative path below it."""

    def __init__(self, url: str) -> None:
        if not url.startswith("file://"):
            raise InputError(url, "a file store URL starts with file://")
        self.url = url
        self.root = Path(url[len("file://") :])
        self.root.mkdir(parents=True, exist_ok=True)

    def _path(self, key: str) -> Path:
        return self.root / check_key(key)

    def put(self, data: bytes, kind: str, suffix: str = "") -> str:
        key = content_key(data, kind, suffix)
        path = self._path(key)
        if path.is_file():
            return key
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return key

    def get(self, key: str) -> bytes:
        path = self._path(key)
        if not path.is_file():
            raise InputError(key, f"no such object in {self.url}")
        return path.read_bytes()

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def keys(self) -> Iterator[str]:
        for p in sorted(self.root.rglob("*")):
            if p.is_file() and not p.name.startswith(".tmp-"):
                rel = p.relative_to(self.root).as_posix()
                try:
                    yield check_key(rel)
                except InputError:
                    continue  # not ours


@STORES.register("file")
def _file(url: str) -> Store:
    return FileStore(url)
