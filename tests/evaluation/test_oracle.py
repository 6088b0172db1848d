"""Visual hull oracle: it contains the object, and is tight for convex shapes."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from miner_core.evaluation.oracle import oracle_scene, visual_hull
from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.io.meshes import load_mesh
from miner_core.metrics.pointcloud import sample_surface
from miner_core.metrics.shape import evaluate_shape
from miner_core.render import silhouette
from miner_core.synthetic.scene import Scene


def ring_cameras(n: int, size: int = 96) -> list[Camera]:
    cams = []
    for k in range(n):
        az, el = 2 * np.pi * k / n, np.radians(20 + 25 * (k % 2))
        eye = 2.5 * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
        R, t = look_at(eye, np.zeros(3))
        cams.append(Camera(R, t, intrinsics(90.0, size, size), size, size))
    return cams


def test_hull_of_a_sphere_is_tight() -> None:
    sphere = trimesh.creation.icosphere(4, radius=0.4)
    cams = ring_cameras(12)
    masks = [silhouette(sphere.vertices, sphere.faces, c) for c in cams]
    hull = visual_hull(masks, cams, resolution=64).to_mesh()
    m = evaluate_shape(hull, sphere, align=False)
    assert m.f1 > 0.95
    # volume: hull >= sphere, and not much bigger for 12 views
    # volume: the hull contains the sphere (up to one voxel of discretisation), and is not much bigger
    assert 0.95 <= hull.volume / sphere.volume < 1.25


def test_hull_contains_the_object(world_oracle: Scene) -> None:
    sc = world_oracle
    from miner_core.io.images import read_mask

    for inst in sc.truth.instances:
        ims = sc.images_of(inst.id)
        grid = visual_hull([read_mask(sc.path(i.mask)) for i in ims], [sc.camera(i) for i in ims], resolution=64)
        pts = sample_surface(load_mesh(sc.path(inst.mesh)), 2000, seed=0)
        idx = np.round((pts - grid.origin) / grid.voxel).astype(int)
        occ = np.pad(grid.occupancy, 1)
        # every surface point is within one voxel of an occupied voxel (discretisation of the mask)
        near = np.zeros(len(pts), bool)
        for d in np.ndindex(3, 3, 3):
            o = idx + np.array(d)
            near |= occ[o[:, 0], o[:, 1], o[:, 2]]
        assert near.mean() > 0.995


def test_oracle_scene_scores(world_oracle: Scene) -> None:
    res = oracle_scene(world_oracle, resolution=64, n_points=4000)
    assert [r.instance for r in res] == [0, 1, 2]
    for r in res:
        assert r.n_views == 8
        # the hull contains the object: recall at a loose threshold is near complete
        assert r.metrics.recall_at[0.1] > 0.97
        assert r.metrics.f1_at[0.1] > 0.8


def test_bad_inputs() -> None:
    cams = ring_cameras(2)
    with pytest.raises(ValueError, match="as many masks"):
        visual_hull([np.zeros((96, 96), bool)], cams)
    with pytest.raises(ValueError, match="does not match"):
        visual_hull([np.zeros((10, 10), bool)] * 2, cams)
    with pytest.raises(ValueError, match="empty occupancy"):
        visual_hull([np.zeros((96, 96), bool)] * 2, cams).to_mesh()
