"""miner_core.pipeline.mining: the keypoints' fallback backbone a run's clusters reconstruct with, and a run
that finds no cluster."""

from __future__ import annotations

from pathlib import Path

import pytest

from miner_core.catalogue.db import open_catalogue
from miner_core.errors import UnknownNameError
from miner_core.features.backbones import resolve_backbone
from miner_core.pipeline.mining import reconstruct_one
from miner_core.settings import Settings


def test_an_unknown_keypoint_fallback_fails_the_run_not_each_cluster(tmp_path: Path) -> None:
    """``SHAPEMINER_KEYPOINT_FALLBACK`` names a backbone: a wrong name raises, listing the valid ones, before
    the cluster is tried (a failed cluster would only be recorded and the run would go on)."""
    (tmp_path / "images").mkdir()
    (tmp_path / "masks").mkdir()
    st = Settings(data_dir=tmp_path / "data", keypoint_fallback="silhouete")
    with pytest.raises(UnknownNameError, match=r"silhouete.*silhouette"):
        reconstruct_one(tmp_path / "run", 0, [], tmp_path / "images", tmp_path / "masks", st, 10,
                        resolve_backbone("dino_vits8", weights_dir=tmp_path / "none"))  # fmt: skip


def test_a_run_with_no_cluster_says_why(tmp_path: Path) -> None:
    """Two objects of 4 views each and a minimum cluster of 9: nothing to reconstruct, and the run's summary,
    its group stage (the API's ``note``) and its page say why and what to do, instead of a bare success with
    0 clusters."""
    from fastapi.testclient import TestClient

    from miner_core.catalogue.queries import run_detail
    from miner_core.pipeline.mining import mine_sequential
    from miner_core.service.app import create_app
    from miner_core.synthetic.world import SynthConfig, generate_world

    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=2, views=4, size=48, seed=3), world)
    st = Settings(data_dir=tmp_path / "data", backbone="silhouette", device="cpu", merge_registered=False,
                  api_token="t" * 16)  # fmt: skip
    summary = mine_sequential(world / "images", world / "masks", "too-few", st, min_size=9, iters=10)
    assert summary["clusters"] == 0 and summary["shapes"] == 0
    reason = summary["no_clusters"]
    assert reason.startswith("no group of at least 9 images") and "of the 8 images used" in reason, reason
    d = run_detail(open_catalogue(st.database_url), "too-few")
    assert d["status"] == "succeeded" and [s["note"] for s in d["stages"] if s["stage"] == "group"] == [reason]
    c = TestClient(create_app(st))
    for url in ("/runs/too-few", "/ops"):  # the run's page, and the ops page's recent runs
        page = c.get(url)
        assert page.status_code == 200 and "group: no group of at least 9 images" in page.text, url
