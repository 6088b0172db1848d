"""`shapeminer embed` and `shapeminer cluster`: the DINO path against transformers, the stand-in on a world."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from transformers import ViTConfig, ViTModel

from miner_core.metrics.clustering import clustering_scores
from miner_core.synthetic.scene import load_scene
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.cli.runner import run
from tests.features.hf_reference import hf_to_official, randomise, rel_err


def test_embed_dino_vits16_matches_transformers(tmp_path: Path) -> None:
    """A random ViT-S/16 built with transformers, saved in the official DINO layout, embedded through the
    CLI with --augmentations 0 on 224 x 224 images: z = [f, f, f] with f the reference CLS feature."""
    cfg = ViTConfig(
        hidden_size=384,
        num_hidden_layers=12,
        num_attention_heads=6,
        intermediate_size=1536,
        patch_size=16,
        image_size=224,
        qkv_bias=True,
        layer_norm_eps=1e-6,
        hidden_act="gelu",
    )
    hf = ViTModel(cfg, add_pooling_layer=False).eval()
    randomise(hf, seed=3)
    torch.save(hf_to_official(hf.state_dict()), tmp_path / "dino_vits16.pth")
    rng = np.random.default_rng(0)
    folder = tmp_path / "imgs"
    folder.mkdir()
    pixels = []
    for i in range(3):
        img = rng.integers(0, 256, (224, 224, 3), dtype=np.uint8)
        cv2.imwrite(str(folder / f"im{i}.png"), img[..., ::-1])  # PNG: lossless, RGB order restored on read
        pixels.append(img)
    r = run(
        "embed",
        "--folder",
        str(folder),
        "--backbone",
        "dino_vits16",
        "--weights",
        str(tmp_path / "dino_vits16.pth"),
        "--augmentations",
        "0",
        "--out",
        str(tmp_path / "e.npz"),
    )
    assert r.returncode == 0, r.stderr
    with np.load(tmp_path / "e.npz") as f:
        names, emb = list(f["names"]), f["embeddings"]
    assert names == ["im0.png", "im1.png", "im2.png"] and emb.shape == (3, 3 * 384)
    x = (np.stack(pixels) / 255.0 - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]
    with torch.no_grad():
        ref = hf(torch.from_numpy(x.transpose(0, 3, 1, 2)).float()).last_hidden_state[:, 0]
    for k in range(3):
        assert rel_err(torch.from_numpy(emb[:, k * 384 : (k + 1) * 384]), ref) < 1e-3


def test_embed_missing_weights_is_one_clear_line(tmp_path: Path) -> None:
    (tmp_path / "imgs").mkdir()
    r = run(
        "embed", "--folder", str(tmp_path / "imgs"), "--backbone", "dino_vitb8", "--weights", str(tmp_path / "no.pth"),
        "--out", str(tmp_path / "e.npz"),
        env={"SHAPEMINER_STRICT": "1"},
    )  # fmt: skip
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and "no.pth" in r.stderr


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("clw") / "w"
    generate_world(SynthConfig(shapes=6, views=6, size=128, seed=100), root)
    return root


def test_cluster_with_masks_on_a_world(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    r = run(
        "cluster", "--folder", str(world / "images"), "--masks", str(world / "masks"), "--json", str(out),
        "--backbone", "silhouette", env={"SHAPEMINER_MERGE_REGISTERED": "true"},  # the default (tests/conftest.py)
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    assert {"images", "clusters", "threshold", "sweep", "backbone", "fallbacks", "skipped"} <= set(data)
    assert data["backbone"] == "silhouette" and data["fallbacks"] == []
    assert sum(c["size"] for c in data["clusters"]) == sum(im["cluster"] is not None for im in data["images"])
    assert all(c["size"] >= 5 for c in data["clusters"])
    truth = {Path(im.file).name: im.instance for im in load_scene(world).truth.images}
    files = [im["file"] for im in data["images"]]
    sc = clustering_scores([truth[f] for f in files], [im["cluster"] for im in data["images"]])
    assert sc.nmi >= 0.7
    rg, n = data["rigid_groups"], len(files)
    assert rg["tried"] and rg["pairs"] == n * (n - 1) // 2  # 36 images: every pair matched
    for g in rg["groups"]:  # a rigid group is one object (the renders' SIFT tracks seldom form one)
        assert len({truth[f] for f in g}) == 1


def test_cluster_falls_back_and_records(world: Path, tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    r = run(
        "cluster", "--folder", str(world / "images"), "--json", str(out), "--augmentations", "2",
        env={"SHAPEMINER_BACKBONE": "dino_vitb16", "SHAPEMINER_WEIGHTS_DIR": str(tmp_path),
             "TORCH_HOME": str(tmp_path / "torch"), "SHAPEMINER_ISNET_MODEL": str(tmp_path / "none.onnx")},
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    data = json.loads(out.read_text())
    used = {(f["component"], f["requested"], f["used"]) for f in data["fallbacks"]}
    assert used == {("backbone", "dino_vitb16", "silhouette"), ("masks", "u2net", "grabcut")}
    assert "warning" in r.stderr


def test_cluster_precomputed_embeddings(tmp_path: Path) -> None:
    from miner_core.synthetic.oracle_features import mixture_embeddings

    mix = mixture_embeddings(60, 16, 4, noise=0.3, seed=0)
    np.savez(tmp_path / "e.npz", names=np.array([f"i{k}.jpg" for k in range(60)]), embeddings=mix.embeddings)
    r = run(
        "cluster",
        "--folder",
        str(tmp_path),
        "--embeddings",
        str(tmp_path / "e.npz"),
        "--json",
        str(tmp_path / "c.json"),
        env={"SHAPEMINER_MERGE_REGISTERED": "true"},  # the default (tests/conftest.py turns it off)
    )
    assert r.returncode == 0, r.stderr
    data = json.loads((tmp_path / "c.json").read_text())
    pred = [im["cluster"] for im in data["images"]]
    assert clustering_scores(mix.labels.tolist(), pred).nmi == pytest.approx(1.0)
    why = "no masked images (precomputed embeddings or an unmasked folder)"
    assert data["rigid_groups"] == {"tried": False, "reason": why}
    assert "warning" not in r.stderr
    r = run("cluster", "--folder", str(tmp_path), "--embeddings", str(tmp_path / "e.npz"), "--json",
            str(tmp_path / "none.json"), "--min-size", "61")  # fmt: skip
    assert r.returncode == 0 and "0 clusters" in r.stdout, r.stderr
    assert "warning: no group of at least 61 images" in " ".join(r.stderr.split()), r.stderr  # and what to do
