"""The ``captions`` benchmark suite: the local caption index (SQLite FTS5, :mod:`miner_core.acquire.captions`).

A parquet file of 100,000 generated captions in the img2dataset layout (``url``, ``caption``, ``key``,
``width``, ``height``, ``similarity``; seed 0; captions such as "a red wooden chair in a kitchen" drawn from
a vocabulary of objects, colours, materials, styles and scenes, 2 % of the rows without a URL) is indexed
through :func:`~miner_core.acquire.captions.open_index` (build seconds, rows per second, index size), then
50 prompts are searched with ``limit=200`` (each once to warm the page cache, then timed: median and p95
milliseconds, images per prompt), and the index is opened again (reuse: no rebuild).
"""

from __future__ import annotations

import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from miner_core.bench.common import peak_rss_mib

OBJECTS = [
    "chair", "armchair", "stool", "sofa", "table", "desk", "lamp", "mug", "teapot", "vase", "bottle",
    "bowl", "plate", "kettle", "clock", "bench", "bicycle", "car", "truck", "boat", "airplane", "guitar",
    "violin", "godzilla figure", "dinosaur toy", "teddy bear", "action figure", "robot toy", "sneaker",
    "boot", "backpack", "helmet", "camera", "laptop", "keyboard", "headphones", "shelf", "cabinet", "bed",
    "mirror", "statue", "sculpture", "skull", "pumpkin", "apple", "banana", "cake", "hat", "umbrella", "drone",
]  # fmt: skip
COLOURS = ["red", "blue", "green", "black", "white", "yellow", "grey", "brown", "pink", "orange", "purple", "golden"]
MATERIALS = ["wooden", "metal", "plastic", "ceramic", "glass", "leather", "stone", "marble", "wicker", "vinyl"]
STYLES = ["vintage", "modern", "antique", "small", "large", "old", "new", "handmade", "miniature", "rustic"]
SCENES = [
    "in a kitchen", "in a living room", "on a white background", "on a wooden floor", "in a garden",
    "on a table", "in a shop window", "at the beach", "in the snow", "on a shelf", "in an office",
    "at a museum", "on the street", "in a bedroom", "under a tree",
]  # fmt: skip
TEMPLATES = [
    "a {colour} {material} {obj} {scene}",
    "{style} {colour} {obj} {scene}",
    "photo of a {material} {obj}",
    "a {style} {obj} for sale, {colour}",
    "close-up of a {colour} {obj} {scene}",
    "{obj} made of {material}, {style} design",
    "the {colour} {obj} next to a {obj2} {scene}",
]
PROMPTS = [
    "chair", "godzilla figure", "mug", "red chair", "wooden chair in a kitchen", "ceramic mug", "teapot",
    "vintage lamp", "blue vase", "glass bottle", "leather sofa", "marble statue", "antique clock",
    "dinosaur toy", "teddy bear on a shelf", "robot toy", "metal stool", "wicker chair in a garden",
    "black guitar", "violin", "bicycle on the street", "red car", "old truck", "boat at the beach",
    "white sneaker", "leather boot", "backpack", "helmet", "vintage camera", "laptop in an office",
    "headphones", "wooden shelf", "cabinet", "bed in a bedroom", "mirror", "stone sculpture", "skull",
    "pumpkin", "green apple", "banana", "cake on a table", "hat", "umbrella in the snow", "drone",
    "golden godzilla figure", "plastic action figure", "handmade bowl", "miniature airplane",
    "armchair in a living room", "desk lamp",
]  # fmt: skip


def captions(n: int, seed: int = 0) -> list[str]:
    """``n`` generated captions (see the module docstring), deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, 1 << 30, size=(n, 7))
    out = []
    for r in pick:
        out.append(
            TEMPLATES[r[0] % len(TEMPLATES)].format(
                obj=OBJECTS[r[1] % len(OBJECTS)],
                obj2=OBJECTS[r[6] % len(OBJECTS)],
                colour=COLOURS[r[2] % len(COLOURS)],
                material=MATERIALS[r[3] % len(MATERIALS)],
                style=STYLES[r[4] % len(STYLES)],
                scene=SCENES[r[5] % len(SCENES)],
            )
        )
    return out


def write_parquet(path: Path, n: int, seed: int = 0) -> None:
    """A parquet file of ``n`` rows in the img2dataset input layout; 2 % of the URLs missing."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    rng = np.random.default_rng(seed + 1)
    missing = rng.random(n) < 0.02
    urls = [None if m else f"https://img.example.org/{i // 1000:03d}/{i:07d}.jpg" for i, m in enumerate(missing)]
    table = pa.table(
        {
            "key": [f"{i:09d}" for i in range(n)],
            "url": urls,
            "caption": captions(n, seed),
            "width": rng.integers(256, 2048, n).astype(np.int32),
            "height": rng.integers(256, 2048, n).astype(np.int32),
            "similarity": rng.uniform(0.25, 0.45, n).astype(np.float32),
        }
    )
    pq.write_table(table, path, row_group_size=20_000)


def bench_captions(n: int = 100_000, limit: int = 200) -> dict[str, Any]:
    """See the module docstring."""
    from miner_core.acquire import captions as cap
    from miner_core.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        pq_path = Path(tmp) / "meta" / "part-00000.parquet"
        pq_path.parent.mkdir()
        write_parquet(pq_path, n)
        settings = Settings(data_dir=Path(tmp) / "data", caption_index=str(pq_path.parent))
        calls: list[tuple[int, int]] = []
        t0 = time.perf_counter()
        index = cap.open_index(settings, progress=lambda done, total: calls.append((done, total)))
        build_seconds = time.perf_counter() - t0
        info = cap.index_info(index)
        mtime = index.stat().st_mtime_ns
        t0 = time.perf_counter()
        again = cap.open_index(settings)
        reuse_seconds = time.perf_counter() - t0
        rebuilt = again != index or again.stat().st_mtime_ns != mtime
        rows = []
        for p in PROMPTS:  # warm the page cache
            cap.search(index, p, limit)
        con = cap.connect_read_only(index)
        for p in PROMPTS:
            t0 = time.perf_counter()
            hits = cap.search(index, p, limit)
            ms = (time.perf_counter() - t0) * 1000
            q = cap.fts_query(cap.query_terms(p))
            with_all = con.execute("SELECT count(*) FROM captions WHERE captions MATCH ?", (q,)).fetchone()[0]
            rows.append({"prompt": p, "images": len(hits), "captions_with_every_word": with_all, "ms": round(ms, 2)})
        con.close()
        index_mib = index.stat().st_size / 2**20
        parquet_mib = pq_path.stat().st_size / 2**20
    ms_all = np.array([r["ms"] for r in rows])
    images = np.array([r["images"] for r in rows])
    return {
        "summary": {
            "captions": n,
            "indexed": info.rows,
            "skipped_without_url": info.skipped,
            "build_seconds": round(build_seconds, 2),
            "rows_per_second": round(n / build_seconds),
            "parquet_mib": round(parquet_mib, 2),
            "index_mib": round(index_mib, 2),
            "prompts": len(PROMPTS),
            "limit": limit,
            "query_ms_median": round(float(np.median(ms_all)), 2),
            "query_ms_p95": round(float(np.percentile(ms_all, 95)), 2),
            "images_per_prompt_mean": round(float(images.mean()), 1),
            "images_per_prompt_min": int(images.min()),
            "prompts_filled_by_or": sum(r["captions_with_every_word"] < limit for r in rows),
            "reopen_seconds": round(reuse_seconds, 4),
            "reopen_rebuilt": rebuilt,
            "progress_calls": len(calls),
            "peak_rss_mib": round(peak_rss_mib(), 1),
        },
        "targets": {"reopen_seconds": "~0 (reused)", "query_ms_p95": "<= 100"},
        "engine": f"SQLite {sqlite3.sqlite_version} FTS5, bm25, tokenize='{cap.TOKENIZER}'",
        "instances": rows,
    }
