"""The ``captions`` prompt source: full-text search over a local caption index.

A user points ``SHAPEMINER_CAPTION_INDEX`` at URL + caption metadata in parquet -- the img2dataset input
layout, as published for COCO, CC3M/CC12M, COYO-700M, LAION and DataComp: a ``url`` column (``URL`` in
LAION) and a caption column (``caption``, ``text`` or ``TEXT``), column names matched case-insensitively,
other columns (``key``, ``width``, ``similarity`` ...) ignored except a licence column (``license`` /
``licence``, any case), which is kept when a file has one. A prompt finds its images by full-text search
over the captions; the index is built once and reused.

The engine is SQLite's FTS5 (in the standard library's ``sqlite3``), ranked by its built-in ``bm25()``
with the ``porter unicode61 remove_diacritics 2`` tokenizer (Unicode-aware case and diacritic folding,
Porter stemming: "chairs" finds "chair"). The issue asked for DuckDB's full-text search "or an equally
well-kept engine, not hand-written"; DuckDB's ``fts`` extension is downloaded at first use from
extensions.duckdb.org, which machines with only package registries cannot reach, while FTS5 ships in
every CPython build, needs nothing installed, and keeps the index in one file that several processes can
read at once.

Index. One SQLite file ``captions-<spec>-<fingerprint>.sqlite`` under ``settings.caption_index_dir``
(default ``<data_dir>/indexes``): ``<fingerprint>`` hashes the inputs (resolved paths, sizes, mtimes, in
order, and the index format), so it is rebuilt exactly when a parquet file changes, is added or removed;
``<spec>`` hashes the spec, so a rebuild removes the stale index of the same spec. A build streams each
file in batches (``pq.ParquetFile.iter_batches``, never a whole file in memory) into a temporary file in
the same folder, fsyncs it and renames it into place atomically; builders of the same index take an
exclusive ``flock`` on a lock file beside it, so a second process waits and then reuses what the first
built instead of building it again (without ``fcntl`` the atomic rename alone keeps the index whole).
Rows without a URL or a caption are skipped and counted. Table ``meta(key, value)`` records the
fingerprint, the number of rows indexed and skipped, the files and the build time; the FTS5 table is
``captions(caption, url UNINDEXED[, licence UNINDEXED])``.

Queries. The prompt is cut into words (runs of letters and digits, NFKC-normalised); each word is quoted
as an FTS5 string, so FTS5 syntax in user text (quotes, ``-``, ``NEAR(``, ``*``, ``:``, ``OR``, ``^``)
is never parsed as syntax; words the tokenizer reduces to nothing are dropped (an empty phrase would make
the whole AND match nothing). All words are ANDed; when that finds fewer than ``limit`` images the OR of
the words fills up the rest (leaving out words found in at least half the captions, such as "a" or "in":
bm25 gives them no weight, so they would only make every caption a match). Results are ranked by bm25
(best first), ties broken by rowid (file order), and deduplicated by URL (COCO has five captions per
image: the best-ranked one is kept). A CJK run without spaces is one token (unicode61 does not segment
it), as in any word-based index.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import re
import sqlite3
import time
import unicodedata
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from miner_core.errors import InputError
from miner_core.io.atomic import atomic_path

if TYPE_CHECKING:
    from miner_core.acquire.download import Item
    from miner_core.settings import Settings

FORMAT = 1  # bump when the index layout changes: every index is then rebuilt
TOKENIZER = "porter unicode61 remove_diacritics 2"
URL_COLUMNS = ("url",)
CAPTION_COLUMNS = ("caption", "text")
LICENCE_COLUMNS = ("license", "licence")
MAX_TERMS = 32
_WORD = re.compile(r"[^\W_]+")

Progress = Callable[[int, int], None]


@dataclass(frozen=True)
class IndexInfo:
    """What an index holds: ``rows`` captions indexed from ``files`` parquet files in ``seconds``,
    ``skipped`` rows without a URL or a caption; ``fingerprint`` of the inputs it was built from."""

    path: Path
    rows: int
    files: int
    seconds: float
    fingerprint: str
    skipped: int = 0


def parquet_files(spec: str) -> list[Path]:
    """The parquet files a spec names: comma-separated files or folders (a folder's ``*.parquet`` files,
    recursively, sorted; hidden ones skipped), in spec order, each once. InputError naming the input when
    the spec is empty, a path does not exist, a folder holds no parquet file or a file is not parquet."""
    entries = [e.strip() for e in spec.split(",") if e.strip()]
    if not entries:
        raise InputError("SHAPEMINER_CAPTION_INDEX", "no parquet files or folders named")
    out: list[Path] = []
    seen: set[Path] = set()
    for entry in entries:
        p = Path(entry).expanduser()
        if p.is_dir():
            found = sorted(
                f
                for f in p.rglob("*.parquet")
                if f.is_file() and not any(part.startswith(".") for part in f.relative_to(p).parts)
            )
            if not found:
                raise InputError(p, "no .parquet files in this folder")
        elif p.is_file():
            found = [p]
        else:
            raise InputError(p, "caption index input not found")
        for f in found:
            _check_parquet(f)
            r = f.resolve()
            if r not in seen:
                seen.add(r)
                out.append(r)
    return out


def _check_parquet(path: Path) -> None:
    try:
        with path.open("rb") as fh:
            head = fh.read(4)
            fh.seek(0, os.SEEK_END)
            if fh.tell() < 12:  # magic, footer length, magic
                raise InputError(path, "not a parquet file")
            fh.seek(-4, os.SEEK_END)
            tail = fh.read(4)
    except OSError as e:
        raise InputError(path, f"unreadable ({e.strerror or e})") from None
    if head != b"PAR1" or tail != b"PAR1":
        raise InputError(path, "not a parquet file")


def fingerprint(files: list[Path]) -> str:
    """A hash of the inputs (resolved paths, sizes, mtimes, in order) and of the index format."""
    parts: list[Any] = [FORMAT, TOKENIZER]
    for f in files:
        st = Path(f).stat()
        parts.append([str(Path(f).resolve()), st.st_size, st.st_mtime_ns])
    return hashlib.sha256(json.dumps(parts).encode()).hexdigest()


def _pick(names: list[str], wanted: tuple[str, ...]) -> str | None:
    lower: dict[str, str] = {}
    for n in names:
        lower.setdefault(n.lower(), n)
    for w in wanted:
        if w in lower:
            return lower[w]
    return None


@dataclass(frozen=True)
class _Layout:
    url: str
    caption: str
    licence: str | None
    rows: int


def _layout(path: Path) -> _Layout:
    import pyarrow.parquet as pq

    try:
        pf = pq.ParquetFile(path)
    except Exception as e:  # pyarrow raises ArrowInvalid, OSError ...
        raise InputError(path, f"not a readable parquet file ({e})") from None
    names = list(pf.schema_arrow.names)
    url = _pick(names, URL_COLUMNS)
    caption = _pick(names, CAPTION_COLUMNS)
    if url is None or caption is None:
        missing = "a url column" if url is None else "a caption column (caption / text)"
        raise InputError(path, f"no {missing} (columns: {', '.join(names) or 'none'})")
    return _Layout(url, caption, _pick(names, LICENCE_COLUMNS), pf.metadata.num_rows)


def _texts(col: Any, path: Path, name: str) -> list[Any]:
    import pyarrow as pa

    t = col.type
    if not (pa.types.is_string(t) or pa.types.is_large_string(t)):
        try:
            col = col.cast(pa.string())
        except Exception:
            raise InputError(path, f"column {name!r} is {t}, not text") from None
    return list(col.to_pylist())


def build_index(
    files: list[Path], index_path: Path, batch_rows: int = 50_000, progress: Progress | None = None
) -> IndexInfo:
    """Build the FTS5 index of ``files`` at ``index_path`` (see the module docstring): streamed in batches
    of ``batch_rows``, written to a temporary file and renamed into place. ``progress(done_rows,
    total_rows)`` is called after each batch (total from the parquet metadata, skipped rows included)."""
    import pyarrow.parquet as pq

    t0 = time.perf_counter()
    files = [Path(f) for f in files]
    if not files:
        raise InputError(index_path, "no parquet files to index")
    layouts = [_layout(f) for f in files]
    fp = fingerprint(files)
    total = sum(lay.rows for lay in layouts)
    has_licence = any(lay.licence for lay in layouts)
    index_path = Path(index_path)
    rows = skipped = done = 0
    with atomic_path(index_path) as tmp:
        con = sqlite3.connect(tmp, isolation_level=None)
        try:
            con.execute("PRAGMA journal_mode=OFF")  # a scratch file: renamed into place only once complete
            con.execute("PRAGMA synchronous=OFF")
            con.execute("PRAGMA cache_size=-65536")
            con.execute("CREATE TABLE meta(key TEXT PRIMARY KEY, value TEXT NOT NULL)")
            cols = "caption, url UNINDEXED" + (", licence UNINDEXED" if has_licence else "")
            con.execute(f"CREATE VIRTUAL TABLE captions USING fts5({cols}, tokenize='{TOKENIZER}')")
            insert = f"INSERT INTO captions VALUES (?, ?{', ?' if has_licence else ''})"
            con.execute("BEGIN")
            for f, lay in zip(files, layouts, strict=True):
                columns = [lay.url, lay.caption] + ([lay.licence] if lay.licence else [])
                for batch in pq.ParquetFile(f).iter_batches(batch_size=batch_rows, columns=columns):
                    urls = _texts(batch.column(0), f, lay.url)
                    caps = _texts(batch.column(1), f, lay.caption)
                    lics = _texts(batch.column(2), f, lay.licence) if lay.licence else [None] * len(urls)
                    good: list[tuple[str | None, ...]] = []
                    for u, c, li in zip(urls, caps, lics, strict=True):
                        u = u.strip() if u else ""
                        c = c.strip() if c else ""
                        if u and c:
                            good.append((c, u, (li.strip() or None) if li else None) if has_licence else (c, u))
                    con.executemany(insert, good)
                    rows += len(good)
                    skipped += len(urls) - len(good)
                    done += len(urls)
                    if progress is not None:
                        progress(done, total)
            con.execute("INSERT INTO captions(captions) VALUES ('optimize')")  # one b-tree: faster queries
            seconds = round(time.perf_counter() - t0, 3)
            meta = {
                "format": FORMAT,
                "tokenizer": TOKENIZER,
                "fingerprint": fp,
                "rows": rows,
                "skipped": skipped,
                "files": [str(f.resolve()) for f in files],
                "licence": has_licence,
                "seconds": seconds,
                "built": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            }
            con.executemany("INSERT INTO meta VALUES (?, ?)", [(k, json.dumps(v)) for k, v in meta.items()])
            con.execute("COMMIT")
        finally:
            con.close()
    return IndexInfo(index_path, rows, len(files), seconds, fp, skipped)


def connect_read_only(index_path: Path) -> sqlite3.Connection:
    """A read-only SQLite connection to the caption index at ``index_path``."""
    return sqlite3.connect(f"{Path(index_path).resolve().as_uri()}?mode=ro", uri=True)


def _meta(con: sqlite3.Connection) -> dict[str, Any]:
    return {k: json.loads(v) for k, v in con.execute("SELECT key, value FROM meta")}


def index_info(index_path: Path) -> IndexInfo:
    """What the index at ``index_path`` holds (its metadata); InputError when it is missing or not one."""
    index_path = Path(index_path)
    if not index_path.is_file():
        raise InputError(index_path, "caption index not found")
    try:
        con = connect_read_only(index_path)
        try:
            m = _meta(con)
        finally:
            con.close()
        return IndexInfo(index_path, int(m["rows"]), len(m["files"]), float(m["seconds"]), str(m["fingerprint"]),
                         int(m["skipped"]))  # fmt: skip
    except (sqlite3.Error, KeyError, TypeError, ValueError) as e:
        raise InputError(index_path, f"not a caption index ({e})") from None


def index_dir(settings: Settings) -> Path:
    """Where the captions source keeps its indexes."""
    return Path(settings.caption_index_dir or Path(settings.data_dir) / "indexes")


def _spec_key(spec: str) -> str:
    roots = [str(Path(e.strip()).expanduser().resolve()) for e in spec.split(",") if e.strip()]
    return hashlib.sha256("\n".join(roots).encode()).hexdigest()[:12]


def index_path_for(spec: str, files: list[Path], directory: Path) -> Path:
    """The index file of ``spec`` (naming ``files``) in ``directory``: named by the spec and by the
    fingerprint of the files as they are now."""
    return Path(directory) / f"captions-{_spec_key(spec)}-{fingerprint(files)[:24]}.sqlite"


def _valid(path: Path, fp: str) -> bool:
    try:
        return path.is_file() and index_info(path).fingerprint == fp
    except InputError:
        return False


@contextlib.contextmanager
def _lock(path: Path) -> Iterator[None]:
    try:
        import fcntl
    except ImportError:  # no flock (Windows): the atomic rename alone keeps the index whole
        yield
        return
    with path.open("a") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh.fileno(), fcntl.LOCK_UN)


def open_index(settings: Settings, progress: Progress | None = None) -> Path:
    """The index of ``settings.caption_index``, built once and reused: an index whose fingerprint matches
    the parquet files as they are now is returned as it is; otherwise it is built (under a lock, so that
    concurrent builders build it once) and the stale indexes of the same spec are removed.
    InputError when the spec names no readable parquet file."""
    files = parquet_files(settings.caption_index)
    directory = index_dir(settings)
    path = index_path_for(settings.caption_index, files, directory)
    fp = fingerprint(files)
    if _valid(path, fp):
        return path
    directory.mkdir(parents=True, exist_ok=True)
    with _lock(directory / f".{path.name}.lock"):
        if not _valid(path, fp):  # another process may have built it while this one waited
            build_index(files, path, progress=progress)
    stale_prefix = f"captions-{_spec_key(settings.caption_index)}-"
    for old in directory.glob(f"{stale_prefix}*.sqlite"):
        if old.name != path.name:
            old.unlink(missing_ok=True)
            (directory / f".{old.name}.lock").unlink(missing_ok=True)
    return path


def _words(text: str) -> list[str]:
    words: list[str] = []
    seen: set[str] = set()
    for w in _WORD.findall(unicodedata.normalize("NFKC", text)):
        if w.casefold() not in seen:
            seen.add(w.casefold())
            words.append(w)
        if len(words) == MAX_TERMS:
            break
    return words


def _tokens(words: list[str]) -> list[list[str]]:
    """The index tokens (folded, stemmed) of each word, by the index's own tokenizer."""
    out: list[list[str]] = [[] for _ in words]
    if not words:
        return out
    mem = sqlite3.connect(":memory:")
    try:
        mem.execute(f"CREATE VIRTUAL TABLE q USING fts5(t, tokenize='{TOKENIZER}')")
        mem.execute("CREATE VIRTUAL TABLE v USING fts5vocab(q, instance)")
        mem.executemany("INSERT INTO q(rowid, t) VALUES (?, ?)", list(enumerate(words)))
        for term, doc in mem.execute("SELECT term, doc FROM v ORDER BY doc, offset"):
            out[int(doc)].append(str(term))
    finally:
        mem.close()
    return out


def query_terms(text: str) -> list[str]:
    """The words of a prompt, as FTS5 will see them: runs of letters and digits (NFKC), each once (case
    folded), at most ``MAX_TERMS``, those the index's tokenizer reduces to no token dropped."""
    words = _words(text)
    return [w for w, toks in zip(words, _tokens(words), strict=True) if toks]


def _quote(term: str) -> str:
    return '"' + term.replace('"', '""') + '"'


def fts_query(terms: list[str], op: str = "AND") -> str:
    """An FTS5 query of ``terms`` joined by ``op`` (AND / OR), each quoted as a string."""
    if op not in ("AND", "OR"):
        raise ValueError(op)
    return f" {op} ".join(_quote(t) for t in terms)


Hit = tuple[str, str, float, "str | None"]  # url, caption, score, licence


def _ranked(con: sqlite3.Connection, query: str, limit: int, licence: bool, exclude: set[str]) -> list[Hit]:
    """The best ``limit`` captions matching ``query`` by (bm25, rowid), one per URL, none in ``exclude``.
    SQLite keeps only the top ``n`` rows while it scores the matches (``ORDER BY ... LIMIT``): ``n``
    grows until enough distinct URLs are found or the matches run out."""
    sql = f"""
        SELECT c.url, c.caption, t.score, {"c.licence" if licence else "NULL"}
        FROM (SELECT rowid AS rid, bm25(captions) AS score FROM captions WHERE captions MATCH ?
              ORDER BY score, rid LIMIT ?) AS t
        JOIN captions AS c ON c.rowid = t.rid ORDER BY t.score, t.rid"""
    n = limit + len(exclude) + 16
    while True:
        out: list[Hit] = []
        seen = set(exclude)
        rows = con.execute(sql, (query, n)).fetchall()
        for u, c, score, li in rows:
            if u not in seen:
                seen.add(u)
                out.append((u, c, -float(score), li))
                if len(out) == limit:
                    return out
        if len(rows) < n:
            return out
        n *= 4


def _informative(con: sqlite3.Connection, terms: list[str], rows: int) -> list[str]:
    """``terms`` less those in at least half the captions: bm25 gives them no weight (FTS5 clamps a
    negative idf to 1e-6), so they would only make the OR fill-up score every caption."""
    con.execute("CREATE VIRTUAL TABLE IF NOT EXISTS temp.vocab USING fts5vocab(main, captions, row)")
    keep = []
    for term, toks in zip(terms, _tokens(terms), strict=True):
        df = [con.execute("SELECT doc FROM temp.vocab WHERE term = ?", (t,)).fetchone() for t in toks]
        if min((d[0] if d else 0) for d in df) * 2 < rows:
            keep.append(term)
    return keep


def _search(index_path: Path, text: str, limit: int) -> list[Hit]:
    terms = query_terms(text)
    if not terms or limit <= 0:
        return []
    con = connect_read_only(index_path)
    try:
        meta = _meta(con)
        licence = bool(meta.get("licence"))
        hits = _ranked(con, fts_query(terms, "AND"), limit, licence, set())
        if len(hits) < limit and len(terms) > 1:
            some = _informative(con, terms, int(meta["rows"])) or terms
            hits += _ranked(con, fts_query(some, "OR"), limit - len(hits), licence, {h[0] for h in hits})
    finally:
        con.close()
    return hits


def search(index_path: Path, text: str, limit: int) -> list[tuple[str, str, float]]:
    """Up to ``limit`` ``(url, caption, score)`` for a prompt, best first (see the module docstring):
    images whose caption has every word, by bm25, then images with some of the words; ``score`` is the
    negated bm25 (higher is better; the OR fill-up is scored by its own query). Each URL once."""
    return [(u, c, s) for u, c, s, _ in _search(index_path, text, limit)]


def caption_search(text: str, num_images: int, settings: Settings) -> Iterator[Item]:
    """The ``captions`` prompt source: up to ``num_images`` items whose captions match ``text``, from the
    index of ``settings.caption_index`` (built on first use). SourceError when no index is configured or
    its inputs are missing or unreadable, raised by the call itself (not on iteration); the search runs
    at once too (a local index: milliseconds)."""
    from miner_core.acquire.download import Item

    path = _index_or_source_error(settings)
    hits = _search(path, text, num_images)
    return iter([Item(url, caption=caption, licence=licence, source="captions") for url, caption, _, licence in hits])


def _need_spec(settings: Settings) -> list[Path]:
    from miner_core.acquire.http_json import SourceError

    if not settings.caption_index.strip():
        raise SourceError(
            "captions source needs SHAPEMINER_CAPTION_INDEX (parquet files or folders with url and caption columns)"
        )
    try:
        return parquet_files(settings.caption_index)
    except InputError as e:
        raise SourceError(f"captions source: {e}") from None


def _index_or_source_error(settings: Settings) -> Path:
    from miner_core.acquire.http_json import SourceError

    _need_spec(settings)
    try:
        return open_index(settings)
    except InputError as e:
        raise SourceError(f"captions source: {e}") from None


def caption_probe(settings: Settings) -> str:
    """Whether the captions source can answer: the index is there (``"index of N captions from K files"``)
    or can be built (every file readable with a url and a caption column; the index is then built on the
    first search, not here, since a large collection takes minutes). SourceError otherwise."""
    from miner_core.acquire.http_json import SourceError

    files = _need_spec(settings)
    path = index_path_for(settings.caption_index, files, index_dir(settings))
    if _valid(path, fingerprint(files)):
        info = index_info(path)
        return f"index of {info.rows} captions from {info.files} file{'s' if info.files != 1 else ''} ({path})"
    try:
        total = sum(_layout(f).rows for f in files)
    except InputError as e:
        raise SourceError(f"captions source: {e}") from None
    return (
        f"{total} rows in {len(files)} parquet file{'s' if len(files) != 1 else ''}, not indexed yet: "
        f"the first search builds {path}"
    )
