"""Opening a store by URL: ``file://PATH`` (:mod:`miner_core.store.file`) or ``s3://bucket/prefix``
(:mod:`miner_core.store.s3`), each registered in :data:`miner_core.store.base.STORES` under its scheme."""

from __future__ import annotations

from miner_core.store.base import STORES, Store


def open_store(url: str) -> Store:
    """The store for ``url`` (``file://PATH`` or ``s3://bucket/prefix``); an unknown scheme lists the valid ones."""
    scheme = url.split("://", 1)[0] if "://" in url else ""
    import miner_core.store.file
    import miner_core.store.s3  # noqa: F401  (register the schemes)

    return STORES.get(scheme)(url)
