"""miner_core.bench.common: the geometry bench's keypoint start on a shape with too few parts for it."""

from __future__ import annotations

import warnings
from pathlib import Path

from miner_core.bench.common import search_inputs
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world


def test_a_mug_keeps_no_view_and_the_start_says_why_without_a_warning(tmp_path: Path) -> None:
    generate_world(SynthConfig(shapes=1, views=4, size=48, seed=3, families=["mug"]), tmp_path / "w")
    scene = load_scene(tmp_path / "w")
    inst = scene.truth.instances[0]
    assert len(inst.parts) == 2  # two anchors: no view can show the three a view needs
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        inp = search_inputs(scene, inst)
    assert inp["keep"] == [] and inp["visibility"] == 0.0 and inp["fact"] is None
    assert "rigid factorization needs at least 3" in inp["error"]
