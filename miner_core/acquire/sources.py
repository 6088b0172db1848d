"""Image sources: where the URLs of a run come from.

Two registries:

- ``SOURCES``: the item sources of ``acquire`` -- ``folder`` (image files under a folder, recursively;
  hidden files and folders ignored; the only source whose items are local files, ``Item.local``) and
  ``urls`` (a list file in the img2dataset conventions: ``.txt`` one URL a line, ``.csv`` / ``.tsv`` /
  ``.jsonl`` / ``.parquet`` with a ``url`` column and an optional ``caption``). Every other source yields
  URLs, which the downloader fetches only when they are http(s): a ``file://`` URL or a path in a list or
  a service's answer is never read.
- ``PROMPT_SOURCES``: the services a text prompt searches, each a :class:`PromptSource` with one
  interface -- ``search(text, num_images, settings)`` yields up to ``num_images`` items (``source`` set to
  its name, with caption, licence and attribution as the service gives them), paging as needed;
  ``probe(settings)`` makes one cheap request and says what the service answered, or raises
  :class:`SourceError` with the reason. Registered: ``wikimedia`` (:mod:`~miner_core.acquire.wikimedia`),
  ``openverse`` (:mod:`~miner_core.acquire.openverse`), ``clip-retrieval`` (:mod:`~miner_core.acquire.knn`,
  a self-hosted back end: the endpoint is required) and ``captions`` (:mod:`miner_core.acquire.captions`,
  imported when used). Their HTTP requests (timeouts, retries, ``Retry-After``, a minimum interval per
  service) go through :mod:`~miner_core.acquire.http_json`; they are configured service endpoints, not
  content URLs, so they do not pass the download guard.
"""

from __future__ import annotations

import csv
import json
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from itertools import islice
from pathlib import Path
from typing import Any

from miner_core.acquire import knn, openverse, wikimedia
from miner_core.acquire.download import Item
from miner_core.acquire.http_json import SourceError
from miner_core.acquire.knn import KnnQuery, knn_items
from miner_core.acquire.openverse import openverse_items
from miner_core.acquire.wikimedia import DEFAULT_WIKIMEDIA_ENDPOINT, wikimedia_items
from miner_core.errors import InputError
from miner_core.io.images import IMAGE_EXTENSIONS
from miner_core.registry import Registry
from miner_core.settings import Settings

__all__ = [
    "DEFAULT_WIKIMEDIA_ENDPOINT",
    "PROMPT_SOURCES",
    "SOURCES",
    "KnnQuery",
    "PromptSource",
    "SourceError",
    "folder_items",
    "knn_items",
    "openverse_items",
    "probe_source",
    "prompt_items",
    "url_list_items",
    "wikimedia_items",
]


def folder_items(folder: Path) -> Iterator[Item]:
    """Image files under ``folder`` (recursive, sorted; hidden files and folders skipped) as local file items."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(folder, "not a folder")
    for p in sorted(folder.rglob("*")):
        rel = p.relative_to(folder)
        if any(part.startswith(".") for part in rel.parts) or not p.is_file():
            continue
        if p.suffix.lower() in (*IMAGE_EXTENSIONS, ".gif"):
            yield Item(str(p.resolve()), local=True, source="folder")


def url_list_items(path: Path) -> Iterator[Item]:
    """The URLs of a list file (see the module docstring); InputError naming the file when malformed."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "URL list not found")
    ext = path.suffix.lower()
    if ext == ".txt":
        for line in path.read_text().splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                yield Item(line.strip(), source="urls")
        return
    rows: Iterator[dict[str, Any]]
    if ext in (".csv", ".tsv"):
        f = path.open(newline="")
        reader = csv.DictReader(f, delimiter="\t" if ext == ".tsv" else ",")
        if "url" not in (reader.fieldnames or []):
            f.close()
            raise InputError(path, f"no 'url' column (columns: {', '.join(reader.fieldnames or [])})")
        rows = iter(reader)
    elif ext == ".jsonl":

        def jsonl() -> Iterator[dict[str, Any]]:
            for n, line in enumerate(path.read_text().splitlines(), 1):
                if not line.strip():
                    continue
                try:
                    yield dict(json.loads(line))
                except (json.JSONDecodeError, TypeError, ValueError):
                    raise InputError(path, f"line {n} is not a JSON object") from None

        rows = jsonl()
    elif ext == ".parquet":
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        if "url" not in table.column_names:
            raise InputError(path, f"no 'url' column (columns: {', '.join(table.column_names)})")
        rows = iter(table.to_pylist())
    else:
        raise InputError(path, f"unsupported URL list {ext!r}: use .txt, .csv, .tsv, .jsonl or .parquet")
    for n, row in enumerate(rows, 1):
        url = row.get("url")
        if not isinstance(url, str) or not url.strip():
            raise InputError(path, f"row {n} has no url")
        cap = row.get("caption")
        yield Item(url.strip(), caption=str(cap) if cap not in (None, "") else None, source="urls")


@dataclass(frozen=True)
class PromptSource:
    """A service that a text prompt searches (see the module docstring).

    Attributes:
        name: the registered name, set as ``Item.source`` on every item.
        search: ``(text, num_images, settings)`` -> up to ``num_images`` items.
        probe: ``(settings)`` -> a short answer ("answers: 12345 results for 'chair'"); SourceError otherwise.
        licence: the licences of its images, in a few words (for docs and ``doctor``).
        rate_limit: the service's published limits and this client's pace, in a few words.
    """

    name: str
    search: Callable[[str, int, Settings], Iterator[Item]]
    probe: Callable[[Settings], str]
    licence: str
    rate_limit: str


def _captions_search(text: str, num_images: int, settings: Settings) -> Iterator[Item]:
    """The captions source's search (``caption_search`` of :mod:`miner_core.acquire.captions`, imported here)."""
    from miner_core.acquire.captions import caption_search

    items = caption_search(text, num_images, settings)
    return (item if item.source else replace(item, source="captions") for item in items)


def _captions_probe(settings: Settings) -> str:
    """The captions source's probe (``caption_probe`` of :mod:`miner_core.acquire.captions`, imported here)."""
    from miner_core.acquire.captions import caption_probe

    return caption_probe(settings)


PROMPT_SOURCES: Registry[PromptSource] = Registry("prompt source")
for _src in (
    PromptSource(wikimedia.NAME, wikimedia.wikimedia_search, wikimedia.wikimedia_probe, wikimedia.LICENCE,
                 wikimedia.RATE_LIMIT),
    PromptSource(openverse.NAME, openverse.openverse_search, openverse.openverse_probe, openverse.LICENCE,
                 openverse.RATE_LIMIT),
    PromptSource(knn.NAME, knn.knn_search, knn.knn_probe, knn.LICENCE, knn.RATE_LIMIT),
    PromptSource("captions", _captions_search, _captions_probe,
                 "per dataset: the captions index's own terms (img2dataset metadata; each image keeps its owner's "
                 "rights)", "local full-text index: no service, no limit"),
):  # fmt: skip
    PROMPT_SOURCES.register(_src.name)(_src)


def prompt_items(name: str, text: str, num_images: int, settings: Settings) -> Iterator[Item]:
    """Up to ``num_images`` items of the prompt source ``name`` for ``text``, each with ``source=name``.
    The name is looked up at once (UnknownNameError listing the valid names), and a source that is not
    configured raises SourceError at once too; service errors come while iterating."""
    src = PROMPT_SOURCES.get(name)
    items = src.search(text, num_images, settings)

    def tagged() -> Iterator[Item]:
        for item in islice(items, max(num_images, 0)):
            yield item if item.source == name else replace(item, source=name)

    return tagged()


def probe_source(name: str, settings: Settings) -> str:
    """The answer of one cheap request to the prompt source ``name`` (SourceError with the reason)."""
    return PROMPT_SOURCES.get(name).probe(settings)


SOURCES: Registry[Callable[..., Iterator[Item]]] = Registry("image source")
SOURCES.register("folder")(folder_items)
SOURCES.register("urls")(url_list_items)
