"""A prompt run end to end from a local caption index: a parquet of URLs and captions (the img2dataset input
layout) names images that a loopback host serves; ``shapeminer mine --prompt`` finds them by full-text
search, downloads them through the guard, computes masks, mines and files shapes with each image's URL,
caption and licence. A prompt that no source answers ends as a failed run with the reason, not a
succeeded one with zero images."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from sqlalchemy import select

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.models import Image, Run
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.cli.runner import run
from tests.conftest import caption_index, image_host


@pytest.fixture()
def photo_host(tmp_path: Path) -> Iterator[tuple[str, Path]]:
    """A world's images served over HTTP on 127.0.0.1 (an image host the guard must be told about)."""
    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=2, views=8, size=64, seed=3), world)
    with image_host(world / "images") as base:
        yield base, world


@pytest.mark.slow
def test_a_prompt_mined_from_a_caption_parquet_files_shapes(
    photo_host: tuple[str, Path], tmp_path: Path, prefect_env: Callable[[Path], dict[str, str]]
) -> None:
    base, world = photo_host
    files = sorted(p.name for p in (world / "images").iterdir())
    index = caption_index(tmp_path / "captions", base, files, "a wooden chair", others=50)
    db = f"sqlite:///{tmp_path}/catalogue.db"
    env = {
        **prefect_env(tmp_path / "prefect"),
        "SHAPEMINER_DATA_DIR": str(tmp_path / "data"),
        "SHAPEMINER_DATABASE_URL": db,
        "SHAPEMINER_STORE_URL": f"file://{tmp_path}/store",
        "SHAPEMINER_BACKBONE": "silhouette",
        "SHAPEMINER_CAPTION_INDEX": str(index),
        "SHAPEMINER_PROMPT_SOURCE": "captions",
        "SHAPEMINER_DOWNLOAD_ALLOW_HOSTS": base.removeprefix("http://"),
    }
    args = ["mine", "--prompt", "chair", "--num-images", "100", "--name", "chairs", "--min-size", "4", "--iters", "60"]
    r = run(*args, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    summary = json.loads(r.stdout[r.stdout.index("{") : r.stdout.rindex("}") + 1])
    assert summary["images"] == len(files) and summary["shapes"] >= 1, summary

    factory = open_catalogue(db)
    with factory() as s:
        run_row = s.scalars(select(Run).where(Run.name == "chairs")).one()
        assert run_row.status == "succeeded" and run_row.source_kind == "prompt"
        acq = run_row.counts["acquisition"]["captions"]
        assert acq["asked"] == 100 and acq["named"] == len(files) and acq["ok"] == len(files), acq
        images = list(s.scalars(select(Image).where(Image.run_id == run_row.id)))
        assert {im.source for im in images} == {f"{base}/{f}" for f in files}  # the URLs, not local paths
        assert all(im.caption and "chair" in im.caption and im.licence == "CC BY 4.0" for im in images)

    # a prompt that no caption matches: a failed run with the source's answer as the reason
    r = run("mine", "--prompt", "zebra", "--num-images", "20", "--name", "zebras", env=env)
    assert r.returncode == 1, r.stdout[-2000:]
    with factory() as s:
        failed = s.scalars(select(Run).where(Run.name == "zebras")).one()
        assert failed.status == "failed" and failed.ended_at is not None
        assert failed.counts["failure"] == {
            "stage": "acquire",
            "reason": "no image acquired: captions answered no image",
        }
        assert failed.counts["acquisition"]["captions"]["named"] == 0
