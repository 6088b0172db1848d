"""The mining flow end to end through Prefect (ephemeral API): a small world mined from a folder, the
catalogue checked against the ground truth, the manifest, and a rerun that adds nothing."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
from sqlalchemy import func, select

from miner_core.catalogue.db import open_catalogue
from miner_core.catalogue.models import Cluster, Image, Pose, Shape
from miner_core.metrics.clustering import clustering_scores
from miner_core.store.file import FileStore
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.cli.runner import run


@pytest.mark.slow
def test_mine_folder_then_export_and_rerun(tmp_path: Path, prefect_env: Callable[[Path], dict[str, str]]) -> None:
    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=3, views=8, size=64, seed=3), world)
    images = tmp_path / "images"
    shutil.copytree(world / "images", images)
    masks = tmp_path / "masks"
    shutil.copytree(world / "masks", masks)
    (images / "broken.jpg").write_bytes(b"\xff\xd8\xff not really")  # a corrupt file: recorded, not fatal
    shutil.copy(masks / "img_0000.png", masks / "broken.png")
    (images / "notes.txt").write_text("not an image")
    # a photo of another size (twice as large) in a cluster of 64 px ones: fitted into their frame, its pose
    # in its own pixels
    for path in (images / "img_0001.jpg", masks / "img_0001.png"):
        small = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(path), cv2.resize(small, (128, 128), interpolation=cv2.INTER_NEAREST))
    db, store_url = f"sqlite:///{tmp_path}/catalogue.db", f"file://{tmp_path}/store"
    env = {
        **prefect_env(tmp_path / "prefect"),
        "SHAPEMINER_DATA_DIR": str(tmp_path / "data"),
        "SHAPEMINER_DATABASE_URL": db,
        "SHAPEMINER_STORE_URL": store_url,
        "SHAPEMINER_BACKBONE": "silhouette",
    }
    args = [
        "mine",
        "--folder",
        str(images),
        "--masks",
        str(masks),
        "--name",
        "e2e",
        "--min-size",
        "4",
        "--iters",
        "100",
    ]
    r = run(*args, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout[r.stdout.index("{") : r.stdout.rindex("}") + 1])
    assert summary["clusters"] >= 2 and summary["shapes"] == summary["clusters"]

    factory = open_catalogue(db)
    store = FileStore(store_url)
    with factory() as s:
        n = {m.__tablename__: s.scalar(select(func.count()).select_from(m)) for m in (Image, Cluster, Shape, Pose)}
        broken = s.scalars(select(Image).where(Image.source.endswith("broken.jpg"))).one()
        assert broken.status == "skipped" and "decodable" in (broken.reason or "")
        for sh in s.scalars(select(Shape)):  # every object a row points at exists
            assert all(store.exists(k) for k in [*sh.mesh_keys.values(), *sh.thumbnail_keys])
        for im in s.scalars(select(Image).where(Image.status == "ok")):
            assert im.store_key and store.exists(im.store_key)
    assert n["images"] == 25 and n["shapes"] == summary["shapes"] and n["poses"] > 0

    out = tmp_path / "manifest.json"
    r = run("export", "--run", "e2e", "--out", str(out), env=env)
    assert r.returncode == 0, r.stderr
    m = json.loads(out.read_text())
    assert {"run", "images", "clusters"} <= set(m)
    truth = {Path(im.file).name: im.instance for im in load_scene(world).truth.images}
    rows = [im for im in m["images"] if im["file"] in truth]
    sc = clustering_scores([truth[im["file"]] for im in rows], [im["cluster"] for im in rows])
    assert sc.purity >= 0.6  # clusters mostly hold one instance (stand-in backbone)
    for c in m["clusters"]:
        if c["shape"] is not None:
            assert Path(c["shape"]["mesh_path"]).is_file() and c["shape"]["mesh_uri"].startswith(store_url)
    posed = [im for im in m["images"] if im["pose"] is not None]
    assert posed and all(len(im["pose"]["R"]) == 3 for im in posed)
    by_file = {im["file"]: im for im in m["images"]}
    assert by_file["broken.jpg"]["status"] == "skipped" and "decodable" in by_file["broken.jpg"]["reason"]
    assert (by_file["img_0001.jpg"]["width"], by_file["img_0001.jpg"]["height"]) == (128, 128)
    K = np.array(by_file["img_0001.jpg"]["pose"]["K"])  # in its own pixels: the principal point near its centre
    assert 40 < K[0, 2] < 88 and 40 < K[1, 2] < 88, K
    assert all(im["status"] == "ok" and im["reason"] is None for im in posed)

    r = run(*args, env=env)  # same name: nothing new
    assert r.returncode == 0, r.stderr[-3000:]
    with factory() as s:
        again = {m.__tablename__: s.scalar(select(func.count()).select_from(m)) for m in (Image, Cluster, Shape, Pose)}
    assert again == n


def test_task_parameters_carry_no_secrets(monkeypatch: pytest.MonkeyPatch) -> None:
    from flows.mining import _settings_json
    from miner_core.settings import Settings, get_settings

    monkeypatch.setenv("SHAPEMINER_S3_SECRET_ACCESS_KEY", "hunter2")
    monkeypatch.setenv("SHAPEMINER_API_TOKEN", "sesame")
    get_settings.cache_clear()
    try:
        params = _settings_json()
        text = json.dumps(params)
        assert "hunter2" not in text and "sesame" not in text and "***" not in text
        assert not {"s3_secret_access_key", "api_token"} & set(params)
        # a task rebuilding its settings from the parameters still finds the secrets in its environment
        rebuilt = Settings(**params)
        assert rebuilt.s3_secret_access_key is not None and rebuilt.s3_secret_access_key.get_secret_value() == "hunter2"
        assert rebuilt.api_token is not None and rebuilt.api_token.get_secret_value() == "sesame"
    finally:
        get_settings.cache_clear()


def test_a_catalogue_password_travels_only_in_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    from flows.mining import _settings_json
    from miner_core.errors import ConfigError
    from miner_core.settings import Settings, get_settings

    url = "postgresql+psycopg://shapeminer:hunter2-db@db.internal:5432/shapeminer"
    monkeypatch.setenv("SHAPEMINER_DATABASE_URL", url)
    get_settings.cache_clear()
    try:
        params = _settings_json()
        assert "hunter2" not in json.dumps(params) and "database_url" not in params
        assert Settings.from_params(params).database_url == url  # a worker with the variable set
        monkeypatch.delenv("SHAPEMINER_DATABASE_URL")  # a worker without it: told, not filed into SQLite
        with pytest.raises(ConfigError, match="SHAPEMINER_DATABASE_URL"):
            Settings.from_params(params)
    finally:
        get_settings.cache_clear()


@pytest.mark.parametrize("name", ["../..", "a/../../b", "/etc", ".."])
def test_the_flows_refuse_an_unsafe_run_name_before_anything_runs(
    name: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A deployment's parameters reach the flow without the API's checks: the flow itself refuses."""
    from flows.mining import mine_folder, mine_prompt
    from miner_core.errors import InputError
    from miner_core.settings import get_settings

    monkeypatch.setenv("SHAPEMINER_DATA_DIR", str(tmp_path / "data"))
    get_settings.cache_clear()
    try:
        with pytest.raises(InputError, match="run name"):
            mine_folder.fn(str(tmp_path), name=name)
        with pytest.raises(InputError, match="run name"):
            mine_prompt.fn("chair", name=name)
    finally:
        get_settings.cache_clear()
    assert not (tmp_path / "data").exists()


def test_unwritable_store_fails_before_any_compute(
    tmp_path: Path, prefect_env: Callable[[Path], dict[str, str]]
) -> None:
    world = tmp_path / "world"
    generate_world(SynthConfig(shapes=1, views=3, size=48, seed=1), world)
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the store folder should be")
    env = {
        **prefect_env(tmp_path / "prefect"),
        "SHAPEMINER_DATA_DIR": str(tmp_path / "data"),
        "SHAPEMINER_DATABASE_URL": f"sqlite:///{tmp_path}/catalogue.db",
        "SHAPEMINER_STORE_URL": f"file://{blocker}/store",
        "SHAPEMINER_BACKBONE": "silhouette",
    }
    r = run("mine", "--folder", str(world / "images"), "--name", "x", env=env)
    assert r.returncode == 1
    assert any(line.startswith("error: ") and str(blocker) in line for line in r.stderr.splitlines()), r.stderr
    assert "masks_task" not in r.stdout + r.stderr  # nothing computed
    assert "Retry 1" not in r.stdout + r.stderr  # at once: a file where a folder should be is not retried


def test_fingerprints_change_with_the_folder_and_not_otherwise(tmp_path: Path) -> None:
    from miner_core.pipeline.mining import code_fingerprint, folder_fingerprint, package_root

    d = tmp_path / "images"
    d.mkdir()
    (d / "a.jpg").write_bytes(b"one")
    first = folder_fingerprint(d, None)
    assert folder_fingerprint(d, None) == first  # pure
    (d / "b.jpg").write_bytes(b"two")
    second = folder_fingerprint(d, None)
    assert second != first  # a file added
    (d / "b.jpg").write_bytes(b"three")
    assert folder_fingerprint(d, None) != second  # rewritten (size changed)
    assert len(code_fingerprint()) == 64 and code_fingerprint() == code_fingerprint()
    root = package_root()  # the whole package, every subpackage's sources (not this module's folder)
    assert (root / "__init__.py").is_file() and (root / "recon" / "optimize.py").is_file()


def test_importing_flows_creates_a_missing_prefect_home(tmp_path: Path) -> None:
    import os
    import subprocess
    import sys

    home = tmp_path / "a" / "b" / "prefect"
    env = {**os.environ, "PREFECT_HOME": str(home)}
    r = subprocess.run([sys.executable, "-c", "import flows"], env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert home.is_dir()
