"""Objects cut by the image border (real photographs): what lies outside a view is not evidence of
background, so a cut view must not carve the shape.

Half of the views of a synthetic object get their principal point moved so that the object leaves the image
by about a third of its width (masks rendered exactly for those cameras). The reconstruction from the true
cameras and the visual hull must score (nearly) as well against the true mesh as with whole views; the hull
scores clearly better than if the cut views' missing part were carved away (the whole-view masks cropped in
place, the cut drawn as background), so the check can tell the two apart.
"""

from __future__ import annotations

import numpy as np

from miner_core.evaluation.oracle import visual_hull
from miner_core.geometry.cameras import Camera
from miner_core.io.meshes import load_mesh
from miner_core.metrics.shape import evaluate_shape
from miner_core.recon.mesh import extract_mesh
from miner_core.recon.optimize import ReconConfig, reconstruct
from miner_core.render.shading import silhouette
from miner_core.synthetic.scene import Scene


def _cut(cam: Camera, shift_px: float) -> Camera:
    K = cam.K.copy()
    K[0, 2] += shift_px
    return Camera(R=cam.R, t=cam.t, K=K, width=cam.width, height=cam.height)


def test_border_cut_views_do_not_carve(world_oracle: Scene) -> None:
    inst = world_oracle.truth.instances[0]
    gt = load_mesh(world_oracle.path(inst.mesh))
    ims = world_oracle.images_of(inst.id)
    v, f = np.asarray(gt.vertices), np.asarray(gt.faces)
    whole_cams = [world_oracle.camera(i) for i in ims]
    whole = [silhouette(v, f, c) for c in whole_cams]
    cut_cams, cut, carved = [], [], []
    for k, (c, m) in enumerate(zip(whole_cams, whole, strict=True)):
        if k % 2:
            cols = np.nonzero(m.any(0))[0]
            shift = c.width - 0.5 - (cols.min() + 0.65 * (cols.max() - cols.min()))  # 35 % leaves the image
            cc = _cut(c, float(shift))
            cm = silhouette(v, f, cc)
            assert cm[:, -1].any(), "the object must touch the border"
            cut_cams.append(cc)
            cut.append(cm)
            wrong = m.copy()  # the same loss of information, drawn as background instead of left unseen
            wrong[:, int(np.round(cols.min() + 0.65 * (cols.max() - cols.min()))) :] = False
            carved.append(wrong)
        else:
            cut_cams.append(c)
            cut.append(m)
            carved.append(m)

    def hull_f1(masks: list[np.ndarray], cams: list[Camera]) -> float:
        return float(evaluate_shape(visual_hull(masks, cams, resolution=64).to_mesh(), gt, align=False).f1)

    f_whole, f_cut, f_carved = hull_f1(whole, whole_cams), hull_f1(cut, cut_cams), hull_f1(carved, whole_cams)
    assert f_cut >= f_whole - 0.03, (f_cut, f_whole)
    assert f_carved < f_cut - 0.05, (f_carved, f_cut)  # the test can tell carving from not carving

    cfg = ReconConfig(iters=300, optimize_rotation=False, optimize_translation=False, optimize_focal=False)

    def recon_f1(masks: list[np.ndarray], cams: list[Camera]) -> float:
        res = reconstruct(masks, cams, cfg)
        return float(evaluate_shape(extract_mesh(res.field, masks, res.cameras).mesh, gt, align=False).f1)

    r_whole, r_cut = recon_f1(whole, whole_cams), recon_f1(cut, cut_cams)
    assert r_cut >= r_whole - 0.05, (r_cut, r_whole)
