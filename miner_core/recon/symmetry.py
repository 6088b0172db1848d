"""Mirror symmetry of a mined shape about its best mirror plane (vertical when its cameras are level): a
check on the cameras that the silhouettes cannot make.

Beyond the paper. On the synthetic worlds wrong cameras carve shapes that fit every silhouette as well as
the true cameras' shape does, and the reprojection loss cannot tell them apart (``docs/method.md``, the
ladder section). Made objects are mostly symmetric about a vertical plane (every family of the synthetic
world: chairs, tables, stools, sofas, shelves, lamps, mugs), and a shape carved by the right cameras keeps
that symmetry, while one carved by cameras tens of degrees off seldom does: on worlds 601 and 602 (rung 4 of
the ladder, 96 and 128 px) the 10 reconstructions of asymmetry at most 0.0208 average F1@0.05 0.69 (9 of them
at least 0.5), the other 14 average 0.49, at the same reprojection losses
(``benchmarks/profiles/mirror-filter.md``). The filter holds only the shapes whose cameras came from co-part
keypoints to it (:func:`miner_core.pipeline.mining.shape_record`).

The asymmetry of a point set ``P`` (N, 3) about the plane through its centroid ``c`` with unit normal ``n``
is the mean of the two directed mean nearest-neighbour distances between ``P`` and its mirror
image ``P - 2 ((P - c) . n) n``, over the diagonal of ``P``'s bounding box (unitless; 0 for a point set
that the mirror maps onto itself). :func:`point_asymmetry` takes the least over the plane's azimuth about
the up direction: a grid of ``step_deg`` on 1500 of the points, its three best angles on all of them and a
bounded scalar refinement around the best. Without an up
direction (cameras that are not level, such as rolled photographs, do not give one: :func:`cameras_up`) it takes
the least over every plane through the centroid: 300 normals of a hemisphere on 1500 of the points, then a
Nelder-Mead refinement of the best three on all of them. (The middlebury dino's hull from its calibrated
cameras, whose rolled views give no up direction, scores 0.016 over every plane and 0.033 over the planes
perpendicular to a wrong up direction.)
:func:`mirror_asymmetry` samples a mesh's surface (``samples`` points, a fixed seed: the same mesh gives the
same figure). Sampling alone leaves a floor: two samplings of one surface are not the same points (about
0.005-0.012 for the synthetic world's true meshes at 5000 samples).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh
from numpy.typing import NDArray
from scipy.optimize import minimize, minimize_scalar
from scipy.spatial import cKDTree

from miner_core.geometry.upright import estimate_up, sphere_directions

F64 = NDArray[np.float64]


@dataclass(frozen=True)
class MirrorSymmetry:
    """The best vertical mirror plane of a shape.

    Attributes:
        asymmetry: the module docstring's figure at that plane (unitless, >= 0).
        normal: (3,) the plane's unit normal, in the shape's frame: horizontal (perpendicular to ``up``) when
            an up direction was given.
        point: (3,) a point of the plane (the samples' centroid), in the shape's frame.
        azimuth_deg: the normal's azimuth about ``up`` in [0, 180), from :func:`horizontal_basis`'s first axis;
            None when every plane was searched (no up direction).
    """

    asymmetry: float
    normal: F64
    point: F64
    azimuth_deg: float | None


def horizontal_basis(up: F64) -> tuple[F64, F64]:
    """Two unit vectors ``(a, b)`` spanning the plane perpendicular to ``up`` (3,), ``b = up x a``."""
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    a = np.cross(u, [1.0, 0.0, 0.0] if abs(u[0]) < 0.9 else [0.0, 0.0, 1.0])
    a /= np.linalg.norm(a)
    return a, np.cross(u, a)


def reflect(points: F64, point: F64, normal: F64) -> F64:
    """(N, 3) ``points`` mirrored about the plane through ``point`` with unit ``normal``."""
    return np.asarray(points - 2 * ((points - point) @ normal)[:, None] * normal)


LEVEL_TOLERANCE = float(np.sin(np.radians(10.0)))
"""Cameras whose x axes are all within 10 degrees of perpendicular to their up direction are level
(:func:`cameras_up`)."""


def cameras_up(R: F64) -> F64 | None:
    """The up direction of cameras (F, 3, 3) (:func:`~miner_core.geometry.upright.estimate_up`) when they are
    level (every x axis within :data:`LEVEL_TOLERANCE` of perpendicular to it), else None."""
    u = estimate_up(R)
    return u if float(np.max(np.abs(np.asarray(R)[:, 0, :] @ u))) <= LEVEL_TOLERANCE else None


def _asymmetry_cost(P: F64, c: F64, diag: float) -> Callable[[F64], float]:
    """The module docstring's figure of ``P`` about the plane through ``c`` with unit normal ``n``. The two
    directed distances are equal: the mirror ``M`` is an isometry and its own inverse, so ``P``'s nearest
    neighbour in ``M P`` is as far from it as ``M p`` is from its nearest neighbour in ``P``; one tree query
    gives both."""
    tree = cKDTree(P)

    def cost(n: F64) -> float:
        return float(tree.query(reflect(P, c, n))[0].mean() / diag)

    return cost


def _checked(points: F64) -> tuple[F64, F64, float]:
    P = np.asarray(points, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) < 2:
        raise ValueError(f"expected (N >= 2, 3) points, got {P.shape}")
    diag = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
    if diag <= 0:
        raise ValueError("the points all coincide")
    return P, P.mean(axis=0), diag


def _unit(theta: float, phi: float) -> F64:
    return np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)])


def any_plane_asymmetry(points: F64, coarse_points: int = 1500, seed: int = 0) -> MirrorSymmetry:
    """The least asymmetry of ``points`` (N, 3) over every mirror plane through their centroid (the module
    docstring's search without an up direction)."""
    P, c, diag = _checked(points)
    sub = _subset(P, coarse_points, seed)
    coarse = _asymmetry_cost(sub, sub.mean(axis=0), float(np.linalg.norm(sub.max(axis=0) - sub.min(axis=0))))
    normals = sphere_directions(600)
    normals = normals[normals[:, 2] >= 0]  # a plane's normal and its opposite are one plane
    starts = normals[np.argsort([coarse(n) for n in normals])[:3]]
    cost = _asymmetry_cost(P, c, diag)
    best: tuple[float, F64] | None = None
    for n0 in starts:
        x0 = [float(np.arccos(np.clip(n0[2], -1, 1))), float(np.arctan2(n0[1], n0[0]))]
        ref = minimize(lambda x: cost(_unit(x[0], x[1])), x0, method="Nelder-Mead",
                       options={"xatol": 1e-5, "fatol": 1e-9, "maxiter": 300})  # fmt: skip
        n = _unit(float(ref.x[0]), float(ref.x[1]))
        if best is None or float(ref.fun) < best[0]:
            best = (float(ref.fun), n)
    assert best is not None
    return MirrorSymmetry(asymmetry=best[0], normal=best[1], point=c, azimuth_deg=None)


def _subset(P: F64, n: int, seed: int = 0) -> F64:
    """``n`` of the points ``P`` drawn without replacement (all of them when there are fewer)."""
    return P if len(P) <= n else P[np.random.default_rng(seed).choice(len(P), n, replace=False)]


def point_asymmetry(points: F64, up: F64 | None, step_deg: float = 3.0, coarse_points: int = 1500) -> MirrorSymmetry:
    """The least asymmetry of ``points`` (N, 3) over vertical mirror planes through their centroid (see the
    module docstring); ``up`` (3,) is the shape's up direction (any length), None to search every plane
    (:func:`any_plane_asymmetry`)."""
    if up is None:
        return any_plane_asymmetry(points)
    P, c, diag = _checked(points)
    a, b = horizontal_basis(up)
    plane_cost = _asymmetry_cost(P, c, diag)
    sub = _subset(P, coarse_points)
    coarse_cost = _asymmetry_cost(sub, c, diag)

    def normal(phi: float) -> F64:
        return np.asarray(np.cos(phi) * a + np.sin(phi) * b)

    def cost(phi: float) -> float:
        return plane_cost(normal(phi))

    step = np.radians(step_deg)
    grid = np.arange(0.0, np.pi, step)
    # the grid on a subset of the points (a fifth of the time), its three best angles, the refinement and the
    # figure on all of them
    top = grid[np.argsort([coarse_cost(normal(float(p))) for p in grid])[:3]]
    at_best, best = min((cost(float(p)), float(p)) for p in top)
    ref = minimize_scalar(cost, bounds=(best - step, best + step), method="bounded", options={"xatol": 1e-7})
    phi, value = (float(ref.x), float(ref.fun)) if ref.fun < at_best else (best, at_best)
    phi %= np.pi
    return MirrorSymmetry(asymmetry=value, normal=normal(phi), point=c, azimuth_deg=float(np.degrees(phi)))


def mirror_asymmetry(mesh: trimesh.Trimesh, up: F64 | None, samples: int = 5000, seed: int = 0) -> MirrorSymmetry:
    """:func:`point_asymmetry` of ``samples`` points drawn on ``mesh``'s surface (area-weighted, ``seed``);
    ``up`` None searches every plane."""
    if len(mesh.faces) == 0:
        raise ValueError("the mesh has no faces")
    pts, _ = trimesh.sample.sample_surface(mesh, samples, seed=seed)
    return point_asymmetry(np.asarray(pts, dtype=np.float64), up)
