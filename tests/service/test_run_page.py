"""A run's page and ``/api/runs/{name}``: a cluster whose reconstruction fails (its masks show nothing) is
listed with its reason, seconds and device beside the stage timings, and counted under its kind."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.lifecycle import RunTracker, start_run
from miner_core.features.backbones import resolve_backbone
from miner_core.pipeline.mining import cluster_timings, file_run, reconstruct_one
from miner_core.service.app import create_app
from miner_core.settings import Settings
from miner_core.synthetic.world import SynthConfig, generate_world


@pytest.mark.filterwarnings("ignore::sklearn.exceptions.ConvergenceWarning")  # blank masks: one distinct point
def test_a_failing_cluster_shows_its_reason_on_the_run_page(tmp_path: Path) -> None:
    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=1, views=5, size=64, seed=3), world)
    files = sorted(p.name for p in (world / "images").iterdir())
    for p in (world / "masks").iterdir():  # masks that show no foreground: the cluster cannot be reconstructed
        cv2.imwrite(str(p), np.zeros((64, 64), np.uint8))
    st = Settings(database_url=f"sqlite:///{tmp_path}/c.db", store_url=f"file://{tmp_path}/store",
                  data_dir=tmp_path / "data", backbone="silhouette", prompt_source="captions",
                  run_launcher="subprocess")  # fmt: skip
    factory = open_catalogue(st.database_url)
    start_run(factory, "blank", "folder", source=str(world / "images"))
    track = RunTracker(factory, "blank")
    track.begin("reconstruct", total=1, unit="clusters")
    rb = resolve_backbone("silhouette", None, st.weights_dir, "cpu")
    res = reconstruct_one(tmp_path / "run", 0, files, world / "images", world / "masks", st, 20, rb)
    assert "error" in res and res["device"] == "cpu" and res["seconds"] > 0
    track.end("reconstruct", done=0, clusters=cluster_timings({0: res}))
    grouping = {"images": [{"file": f} for f in files], "clusters": [{"id": 0, "files": files}], "threshold": 0.5}
    summary = file_run(st.database_url, st.store_url, "blank", "folder", world / "images", grouping, {0: res},
                       st.accept_max_loss)  # fmt: skip
    assert summary["shapes"] == 0 and summary["failed_clusters"] == {"0": res["error"]}

    with TestClient(create_app(st)) as client:
        run = client.get("/api/runs/blank").json()
        page = client.get("/runs/blank")
        ops = client.get("/ops").text
    assert run["status"] == "succeeded"  # the run went on and filed; the cluster is what failed
    assert run["cluster_timings"] == [{"cluster": 0, "seconds": res["seconds"], "device": "cpu", "error": res["error"]}]
    assert run["failure_kinds"] == {res["error"]: 1}
    assert page.status_code == 200
    assert f"failed: {res['error']}" in page.text and 'class="failed"' in page.text
    assert '<tr data-stage="reconstruct"><td>reconstruct</td><td>0</td><td>1</td>' in page.text
    row = ops[ops.index('<tr data-run="blank">') :]
    row = row[: row.index("</tr>")]
    assert row.endswith("<td>1</td><td>0</td>"), row  # on /ops: 1 failed cluster, 0 fallbacks
