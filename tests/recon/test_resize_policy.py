"""reconstruct_cluster's resize policy and recentring: it works at the working size around the object's
centre, and writes the cameras back in each photo's own pixel frame and the given world frame."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from miner_core.recon.cluster_reconstruction import reconstruct_cluster
from miner_core.recon.optimize import ReconConfig
from miner_core.synthetic.scene import Scene


def test_frozen_cameras_come_back_as_given(world_oracle: Scene, tmp_path: Path) -> None:
    inst = world_oracle.truth.instances[1]
    ims = world_oracle.images_of(inst.id)
    offset = np.array([0.3, -0.2, 0.1])  # the given world frame's origin is off the object
    listing = []
    for im in ims:
        cam = world_oracle.camera(im)
        # a world frame shifted by -offset: x' = x - offset, so t' = t + R offset
        listing.append({"file": Path(im.file).name, "R": cam.R.tolist(), "t": (cam.t + cam.R @ offset).tolist(),
                        "K": cam.K.tolist()})  # fmt: skip
    cams_file = tmp_path / "cameras.json"
    cams_file.write_text(json.dumps({"images": listing}))
    cfg = ReconConfig(iters=60, optimize_rotation=False, optimize_translation=False, optimize_focal=False)
    out = reconstruct_cluster(world_oracle.root / "images", tmp_path / "out", cfg,
                              masks_dir=world_oracle.root / "masks", cameras_file=cams_file, max_side=48)  # fmt: skip
    assert out.report.working_size == (48, 48) and out.report.image_size == (96, 96)
    assert set(out.report.to_json()["init"]) == {"source", "recentred_origin"}  # a given-cameras start's keys
    centre = np.asarray(out.report.init.recentred_origin)
    assert np.linalg.norm(centre - (-offset)) < 0.1  # the object's centre in the given frame (near -offset)
    written = json.loads(out.cameras_json.read_text())["images"]
    for given, got in zip(listing, written, strict=True):  # frozen cameras pass through float32 parameters
        for k in ("R", "t", "K"):
            np.testing.assert_allclose(got[k], given[k], rtol=1e-6, atol=1e-6, err_msg=k)
    # the mesh is in the given frame too: its centre is near the object's
    import trimesh

    mesh = trimesh.load(out.mesh_ply, force="mesh")
    assert np.linalg.norm(mesh.bounding_box.centroid - (-offset)) < 0.15
