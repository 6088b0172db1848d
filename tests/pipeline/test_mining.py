"""miner_core.pipeline.mining: the keypoints' fallback backbone a run's clusters reconstruct with."""

from __future__ import annotations

from pathlib import Path

import pytest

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
