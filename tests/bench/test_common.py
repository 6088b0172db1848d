"""miner_core.bench.common: the geometry bench's keypoint start on a shape with too few parts for it, and a
profile's files."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import pytest

from miner_core.bench.common import search_inputs, summary_bullets, write_profile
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


def test_a_profile_is_written_as_json_and_markdown_with_its_machine_and_command(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "benchmarks" / "profiles").mkdir(parents=True)
    res = {"machine": {"cpu": "Test CPU", "cpus": 2, "torch": "2.13.0+cpu", "gpu": None}, "seconds": 7, "rows": [1]}
    md = write_profile("view-order", res, "A title", "how to read it", ["| a |", "| --- |", "| 1 |"])
    assert json.loads((tmp_path / "benchmarks/profiles/view-order.json").read_text()) == res
    lines = md.read_text().splitlines()
    assert md == Path("benchmarks/profiles/view-order.md") and lines[0] == "# A title" and lines[-1] == "| 1 |"
    assert "on Test CPU (2 CPUs), torch 2.13.0+cpu, GPU: none, 7 s." in lines[2]
    assert "Command: `.venv/bin/python benchmarks/profiles/view_order.py` (how to read it)." in lines[2]
    # a variant chosen by environment names its own command: its stem's suffix is not a script
    md = write_profile("view-order-dinov2", res, "A title", "how", [], "BACKBONE=x .venv/bin/python a/view_order.py")
    assert "Command: `BACKBONE=x .venv/bin/python a/view_order.py` (how)." in md.read_text().splitlines()[2]


def test_summary_bullets_name_each_figure_and_mark_a_missing_one() -> None:
    bullets = summary_bullets({"one_run": {"f1_mean": 0.68041, "ratio_to_oracle_mean": None, "end_deg": 58.0}})
    assert bullets == ["* one_run: f1 mean 0.68041, ratio to oracle mean -, end deg 58"]
