"""View agreement against closed forms: a sphere seen by cameras on a ring, its silhouettes rendered exactly
by ray-sphere intersection. Every view of the sphere is explained by the hull of the others; a mask twice the
silhouette's radius leaves 3/4 of itself unexplained; a view at a wrong pose, or showing another object,
stands out while the rest stay explained; a view cut by the image border carves nothing."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.recon.agreement import view_agreement

RADIUS = 0.3
SIZE = 96
FOCAL = 110.0


def _ring(n: int, elevation: float = 0.5, distance: float = 2.0) -> list[Camera]:
    cams = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        eye = distance * np.array([np.cos(a) * np.cos(elevation), np.sin(elevation), np.sin(a) * np.cos(elevation)])
        R, t = look_at(eye, np.zeros(3))
        cams.append(Camera(R=R, t=t, K=intrinsics(FOCAL, SIZE, SIZE), width=SIZE, height=SIZE))
    return cams


def _sphere_mask(cam: Camera, radius: float = RADIUS, centre: NDArray[np.float64] | None = None) -> NDArray[np.bool_]:
    """Pixels whose ray through the pixel centre meets the sphere (closed form: discriminant >= 0)."""
    c = np.zeros(3) if centre is None else centre
    jj, ii = np.meshgrid(np.arange(cam.width), np.arange(cam.height), indexing="xy")
    pix = np.stack([jj.ravel(), ii.ravel(), np.ones(jj.size)], axis=1)
    d = (cam.R.T @ np.linalg.solve(cam.K, pix.T)).T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    oc = cam.center - c
    b = d @ oc
    disc = b**2 - (oc @ oc - radius**2)
    return (disc >= 0).reshape(cam.height, cam.width)


def _disc(cam: Camera, radius_px: float) -> NDArray[np.bool_]:
    jj, ii = np.meshgrid(np.arange(cam.width), np.arange(cam.height), indexing="xy")
    return np.asarray((jj - cam.K[0, 2]) ** 2 + (ii - cam.K[1, 2]) ** 2 <= radius_px**2)


def test_views_of_one_sphere_all_agree() -> None:
    cams = _ring(8)
    masks = [_sphere_mask(c) for c in cams]
    ag = view_agreement(masks, cams, bound=0.5)
    # the hull of the others contains the sphere: only voxelisation at the silhouette's rim is missed
    assert ag.unexplained.max() < 0.05
    assert ag.fraction_disagreeing == 0.0


def test_a_mask_twice_the_silhouette_leaves_three_quarters_unexplained() -> None:
    cams = _ring(8)
    cams.append(cams[3])  # a twin of view 3 bounds the others' hull, seen from there, to the sphere's silhouette
    masks = [_sphere_mask(c) for c in cams]
    # the silhouette's angular radius is asin(r / d); its image radius f tan(asin(r / d))
    r_px = FOCAL * np.tan(np.arcsin(RADIUS / 2.0))
    masks[3] = _disc(cams[3], 2 * r_px)
    ag = view_agreement(masks, cams, bound=0.5)
    assert ag.unexplained[3] == pytest.approx(0.75, abs=0.03)
    assert np.delete(ag.unexplained, 3).max() < 0.05  # one ragged mask does not carve the others (misses)
    assert list(np.flatnonzero(ag.disagreeing)) == [3]


def test_a_view_at_a_wrong_pose_or_of_another_object_stands_out() -> None:
    cams = _ring(10)
    masks = [_sphere_mask(c) for c in cams]
    # view 2 sees a sphere moved sideways by its own radius (another object, or the pose of another place)
    masks[2] = _sphere_mask(cams[2], centre=cams[2].R[0] * RADIUS)
    ag = view_agreement(masks, cams, bound=0.5)
    assert ag.unexplained[2] > 0.3
    assert np.delete(ag.unexplained, 2).max() < 0.05
    assert ag.fraction_disagreeing == pytest.approx(0.1)


def test_two_objects_in_one_cluster_disagree_both_ways() -> None:
    """Half the views show a sphere, half a smaller sphere beside it: both groups are left unexplained."""
    cams = _ring(10)
    other = np.array([0.4, 0.0, 0.0])
    masks = [_sphere_mask(c) if k % 2 == 0 else _sphere_mask(c, 0.2, other) for k, c in enumerate(cams)]
    ag = view_agreement(masks, cams, bound=0.6)
    assert ag.fraction_disagreeing >= 0.8
    agree = view_agreement([_sphere_mask(c) for c in cams], cams, bound=0.6)
    assert ag.median_unexplained > agree.median_unexplained + 0.3


def test_a_view_cut_by_the_border_carves_nothing() -> None:
    cams = _ring(8)
    K = cams[1].K.copy()
    K[0, 2] += 0.45 * SIZE  # the sphere leaves the image by about a third of its width
    cams[1] = Camera(R=cams[1].R, t=cams[1].t, K=K, width=SIZE, height=SIZE)
    masks = [_sphere_mask(c) for c in cams]
    assert masks[1][:, -1].any()  # the mask touches the border: the sphere is cut
    ag = view_agreement(masks, cams, bound=0.5)
    assert ag.unexplained.max() < 0.05


def test_bad_input_names_the_problem() -> None:
    cams = _ring(4)
    masks = [_sphere_mask(c) for c in cams]
    with pytest.raises(ValueError, match="as many masks as cameras"):
        view_agreement(masks[:3], cams, bound=0.5)
    with pytest.raises(ValueError, match="at least 3 views"):
        view_agreement(masks[:2], cams[:2], bound=0.5)
    with pytest.raises(ValueError, match="mask 0 of shape"):
        view_agreement([masks[0][:10], *masks[1:]], cams, bound=0.5)
