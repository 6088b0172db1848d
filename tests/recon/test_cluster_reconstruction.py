"""`shapeminer reconstruct` on a small world: outputs, formats and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from miner_core.errors import InputError
from miner_core.io.meshes import load_mesh
from miner_core.recon.cluster_reconstruction import reconstruct_cluster
from miner_core.recon.optimize import ReconConfig
from miner_core.recon.report import ClusterReport
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.cli.runner import run


@pytest.fixture(scope="module")
def small_world(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    out = tmp_path_factory.mktemp("rworld")
    generate_world(SynthConfig(shapes=1, views=6, size=64, seed=4, families=["table"]), out)
    return load_scene(out)


def cameras_file(scene: Scene, path: Path) -> Path:
    path.write_text(
        json.dumps({"images": [{"file": im.file, "R": im.R, "t": im.t, "K": im.K} for im in scene.images_of(0)]})
    )
    return path


def test_cli_with_cameras(small_world: Scene, tmp_path: Path) -> None:
    cams = cameras_file(small_world, tmp_path / "cams.json")
    out = tmp_path / "out"
    r = run(
        "reconstruct",
        "--folder",
        str(small_world.root / "images"),
        "--cameras",
        str(cams),
        "--out",
        str(out),
        "--iters",
        "150",
        "--freeze-cameras",
    )
    assert r.returncode == 0, r.stderr
    for name in ("mesh.ply", "mesh.glb", "cameras.json", "report.json"):
        assert (out / name).is_file()
    rep = json.loads((out / "report.json").read_text())
    assert len(rep["images"]) == 6 and rep["init"]["source"] == "cameras"
    assert 0 <= rep["cluster"]["one_minus_iou"] < 0.3
    # the true cameras of one object: every view is explained by the hull of the others
    assert rep["cluster"]["views_disagreeing"] == 0.0 and max(i["unexplained"] for i in rep["images"]) < 0.1
    cj = json.loads((out / "cameras.json").read_text())
    np.testing.assert_allclose(cj["images"][0]["R"], small_world.images_of(0)[0].R, atol=1e-5)  # frozen
    assert len(load_mesh(out / "mesh.glb").faces) > 0


def test_keypoints_path(tmp_path: Path) -> None:
    """Keypoints -> factorization -> Eq. 4 -> bundle adjustment, with every anchor given (exact projections)."""
    generate_world(SynthConfig(shapes=1, views=6, size=64, seed=2, families=["chair"]), tmp_path / "w")
    sc = load_scene(tmp_path / "w")
    ims = sc.images_of(0)
    assert len(ims[0].keypoints) >= 4
    kp = {"images": [{"file": im.file, "points": [[u, v] for u, v, _ in im.keypoints]} for im in ims]}
    (tmp_path / "kp.json").write_text(json.dumps(kp))
    res = reconstruct_cluster(
        sc.root / "images", tmp_path / "o", ReconConfig(iters=100), keypoints_file=tmp_path / "kp.json"
    )
    init = res.report.init
    assert init.source == "keypoints" and init.perspective_residual_px is not None
    assert len(init.perspective_residual_px) == 6
    assert init.camera_prior == "upright"  # the default
    ps = init.pose_search  # on by default: both starts raced, the lower converged loss was kept
    assert ps is not None
    assert ps["twin"] in ("direct", "reversed") and set(ps["twin_coherence"]) == {"direct", "reversed"}
    assert ps["twin_coherence"][ps["twin"]] == max(ps["twin_coherence"].values()) == ps["coherence_after"]
    assert len(ps["rounds"]) == 1  # one alternation; a bundle adjustment only if it changed a view
    ran_again = bool(ps["rounds"][0]["views_changed"])
    starts = {"keypoints", "silhouette"} | ({"reselected"} if ran_again else set())
    assert set(ps["race_score"]) == set(ps["steps"]) == starts
    assert set(ps["converged_loss"]) == {n for n, k in ps["steps"].items() if k == 100}  # those that went on
    assert ps["converged_loss"][ps["chosen"]] == min(ps["converged_loss"].values()) and ps["steps"][ps["chosen"]] == 100
    assert all(k in (50, 100) for k in ps["steps"].values())  # the race point: 50 steps (the least window)
    assert 0.0 <= ps["coherence_before"] <= ps["coherence_after"] <= 1.0
    assert set(ps["views_changed"]) <= {im.file.rsplit(".", 1)[0] for im in ims}
    assert np.median(init.factorization_residual_px or []) < 5.0  # perspective data, orthographic model
    assert res.mesh_ply.is_file()
    assert res.report.cluster.one_minus_iou < 0.5
    written = json.loads(res.report_json.read_text())  # the file is the report's JSON form, and reads back
    assert written == res.report.to_json() and ClusterReport.model_validate(written).to_json() == written
    assert written["init"]["left_out"] == [] and "recentred_origin" not in written["init"]  # a keypoint start's keys
    paper = reconstruct_cluster(
        sc.root / "images",
        tmp_path / "p",
        ReconConfig(iters=10),
        keypoints_file=tmp_path / "kp.json",
        camera_prior="none",
    )
    assert paper.report.init.camera_prior == "none"
    assert "upright" in (paper.report.init.pose_search or {})["skipped"]  # needs level cameras: recorded, not run
    off = reconstruct_cluster(
        sc.root / "images",
        tmp_path / "q",
        ReconConfig(iters=10),
        keypoints_file=tmp_path / "kp.json",
        pose_search=False,
    )
    assert off.report.init.pose_search is None and "pose_search" not in off.report.to_json()["init"]
    r = run(
        "reconstruct",
        "--folder",
        str(sc.root / "images"),
        "--keypoints",
        str(tmp_path / "kp.json"),
        "--camera-prior",
        "tilted",
        "--out",
        str(tmp_path / "x"),
    )
    assert r.returncode == 1 and "--camera-prior" in r.stderr and "valid: none, upright" in r.stderr


def test_bad_inputs(small_world: Scene, tmp_path: Path) -> None:
    folder = small_world.root / "images"
    cams = cameras_file(small_world, tmp_path / "c.json")
    with pytest.raises(InputError, match="at most one"):
        reconstruct_cluster(folder, tmp_path / "o", ReconConfig(iters=1), cameras_file=cams, keypoints_file=cams)
    with pytest.raises(InputError, match="need a backbone"):
        reconstruct_cluster(folder, tmp_path / "o", ReconConfig(iters=1))
    bad = tmp_path / "nan.json"
    ims = small_world.images_of(0)
    bad.write_text(json.dumps({"images": [{"file": im.file, "points": [[float("nan"), 1.0]] * 4} for im in ims]}))
    with pytest.raises(InputError, match="NaN or infinite keypoint"):
        reconstruct_cluster(folder, tmp_path / "o", ReconConfig(iters=1), keypoints_file=bad)
    few = tmp_path / "few.json"
    few.write_text(json.dumps({"images": json.loads(cams.read_text())["images"][:2]}))
    with pytest.raises(InputError, match="at least 3 views"):
        reconstruct_cluster(folder, tmp_path / "o", ReconConfig(iters=1), cameras_file=few)
    missing = tmp_path / "m.json"
    missing.write_text(
        json.dumps({"images": [{"file": "images/nope.jpg", "R": ims[0].R, "t": ims[0].t, "K": ims[0].K}]})
    )
    with pytest.raises(InputError, match="nope: no image"):
        reconstruct_cluster(folder, tmp_path / "o", ReconConfig(iters=1), cameras_file=missing)
    r = run(
        "reconstruct", "--folder", str(folder), "--cameras", str(tmp_path / "absent.json"), "--out", str(tmp_path / "o")
    )
    assert r.returncode == 1 and "absent.json: missing" in r.stderr


def test_copart_keypoints_path(tmp_path: Path) -> None:
    """Neither file: co-part keypoints of the folder's images (the stand-in backbone here) -> factorization
    -> bundle adjustment; the report says where the keypoints came from."""
    generate_world(SynthConfig(shapes=1, views=8, size=96, seed=5, families=["chair"]), tmp_path / "w")
    out = tmp_path / "o"
    r = run(
        "reconstruct",
        "--folder",
        str(tmp_path / "w" / "images"),
        "--backbone",
        "silhouette",
        "--out",
        str(out),
        "--iters",
        "120",
    )
    assert r.returncode == 0, r.stderr
    init = json.loads((out / "report.json").read_text())["init"]
    assert init["source"] == "copart" and init["backbone"] == "silhouette" and init["fallbacks"] == []
    # SHAPEMINER_TRACKS=auto tried point tracks first: the renders' per-image textures give none that hold
    assert init["tracks_choice"]["used"] == "copart" and init["tracks_choice"]["reason"].startswith("point tracks")
    assert len(init["perspective_residual_px"]) + len(init["left_out"]) == 8
    assert all("co-part keypoints" in x["reason"] for x in init["left_out"])
    assert (out / "mesh.ply").is_file()


def test_cutouts_need_no_mask_folder(small_world: Scene, tmp_path: Path) -> None:
    """A folder of cut-outs (RGBA, alpha = the world's mask) and no mask folder: each image's alpha is its mask;
    one image without transparency is an error naming it and saying what to pass."""
    from PIL import Image

    from miner_core.io.images import read_mask
    from miner_core.recon.cluster_reconstruction import read_cluster

    folder = tmp_path / "cut" / "images"
    folder.mkdir(parents=True)
    ims = small_world.images_of(0)
    truth = [read_mask(small_world.path(im.mask)) for im in ims]
    for im, m in zip(ims, truth, strict=True):
        rgb = np.asarray(Image.open(small_world.path(im.file)).convert("RGB"))
        Image.fromarray(np.dstack([rgb, m.astype(np.uint8) * 255]), "RGBA").save(folder / f"{Path(im.file).stem}.png")
    cams = cameras_file(small_world, tmp_path / "cams.json")
    got = read_cluster(folder, tmp_path / "cut" / "masks", cameras_file=cams)
    assert len(got.masks) == len(truth) and all(np.array_equal(a, b) for a, b in zip(got.masks, truth, strict=True))
    first = folder / f"{Path(ims[0].file).stem}.png"
    Image.open(first).convert("RGB").save(first)  # its transparency gone
    with pytest.raises(InputError, match=rf"{first.name}: no mask: .*masks is not a folder \(pass --masks\)"):
        read_cluster(folder, tmp_path / "cut" / "masks", cameras_file=cams)


def test_keypoint_fallback_when_the_backbones_parts_cannot_factorize(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A backbone whose co-part stage keeps 3 parts (as DINOv2 does on the ladder's small renders) gives no
    factorization; with a fallback backbone the cluster gets the fallback's co-part cameras, exactly those of
    running it directly, and the report records the substitution and why; without one the error stands."""
    import miner_core.recon.cluster_reconstruction as cr
    from miner_core.features.backbones import resolve_backbone

    generate_world(SynthConfig(shapes=1, views=6, size=64, seed=5, families=["chair"]), tmp_path / "w")
    folder = tmp_path / "w" / "images"
    standin = resolve_backbone("silhouette").backbone
    real = cr.copart_keypoints

    class Blind:
        name = "blind"

    def three_parts(folder: Path, stems: list[str], masks: list[np.ndarray], backbone: object, fits: object) -> tuple:
        if getattr(backbone, "name", None) != "blind":
            return real(folder, stems, masks, backbone, fits)
        pts, info = real(folder, stems, masks, standin, fits)
        return pts[:, :3], {**info, "backbone": "blind"}

    monkeypatch.setattr(cr, "copart_keypoints", three_parts)
    cfg = ReconConfig(iters=40)
    with pytest.raises(InputError, match="needs at least 4 points, got 3"):
        reconstruct_cluster(folder, tmp_path / "none", cfg, backbone=Blind(), keypoint_source="copart")
    fast = {"keypoint_source": "copart", "pose_search": False}
    got = reconstruct_cluster(folder, tmp_path / "fb", cfg, backbone=Blind(), keypoint_fallback=standin, **fast)
    direct = reconstruct_cluster(folder, tmp_path / "direct", cfg, backbone=standin, **fast)
    init = got.report.to_json()["init"]
    assert init["backbone"] == "silhouette" and len(init["fallbacks"]) == 1
    fb = init["fallbacks"][0]
    assert (fb["component"], fb["requested"], fb["used"]) == ("keypoints", "blind", "silhouette")
    assert "needs at least 4 points, got 3" in fb["reason"]
    a = json.loads(got.cameras_json.read_text())["images"]
    b = json.loads(direct.cameras_json.read_text())["images"]
    np.testing.assert_allclose([c["R"] for c in a], [c["R"] for c in b], atol=1e-9)
    assert got.report.cluster.reprojection_loss == pytest.approx(direct.report.cluster.reprojection_loss, abs=1e-9)
