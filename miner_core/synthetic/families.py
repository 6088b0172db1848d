"""Procedural families of rigid, part-structured objects for the synthetic world.

Each family draws continuous proportions and discrete variants from a seeded generator and returns its
parts as separate triangle meshes in a y-up object frame (the floor at the lowest y). The world module
normalises the whole object (bounding-box centre at the origin, longest side 1).

Families are chosen by name from :data:`FAMILIES`; an unknown name raises with the valid names.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from trimesh import creation

from miner_core.registry import Registry


@dataclass
class PartMesh:
    """One named rigid part of an object (y-up object frame)."""

    name: str
    mesh: trimesh.Trimesh


@dataclass
class ObjectSpec:
    """A generated object: its family, its parts and the discrete/continuous variant it drew."""

    family: str
    parts: list[PartMesh]
    variant: dict[str, Any] = field(default_factory=dict)


FamilyFn = Callable[[np.random.Generator], ObjectSpec]
FAMILIES: Registry[FamilyFn] = Registry("shape family")


def _box(extents: tuple[float, float, float], center: tuple[float, float, float]) -> trimesh.Trimesh:
    m = creation.box(extents=extents)
    m.apply_translation(center)
    return m


def _rot(axis: str, angle: float) -> np.ndarray:
    ax = {"x": [1, 0, 0], "y": [0, 1, 0], "z": [0, 0, 1]}[axis]
    return trimesh.transformations.rotation_matrix(angle, ax)


def _cyl(radius: float, height: float, center: tuple[float, float, float], sections: int = 24) -> trimesh.Trimesh:
    """Cylinder with its axis along y."""
    m = creation.cylinder(radius=radius, height=height, sections=sections)
    m.apply_transform(_rot("x", np.pi / 2))
    m.apply_translation(center)
    return m


def _frustum(r_bottom: float, r_top: float, height: float, y0: float, sections: int = 24) -> trimesh.Trimesh:
    """Closed truncated cone along y from y0 to y0 + height."""
    profile = np.array([[0.0, 0.0], [r_bottom, 0.0], [r_top, height], [0.0, height]])
    m = creation.revolve(profile, sections=sections)  # revolves about z
    m.apply_transform(_rot("x", -np.pi / 2))
    m.apply_translation((0.0, y0, 0.0))
    return m


def _merge(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    merged = trimesh.util.concatenate(meshes)
    assert isinstance(merged, trimesh.Trimesh)
    return merged


def _legs(
    rng: np.random.Generator, w: float, d: float, height: float, thick: float, round_legs: bool, splay: float = 0.0
) -> list[PartMesh]:
    parts = []
    for name, sx, sz in (
        ("leg_front_left", -1, 1),
        ("leg_front_right", 1, 1),
        ("leg_back_left", -1, -1),
        ("leg_back_right", 1, -1),
    ):
        cx, cz = sx * (w / 2 - thick / 2), sz * (d / 2 - thick / 2)
        leg = _cyl(thick / 2, height, (0, 0, 0), 12) if round_legs else _box((thick, height, thick), (0, 0, 0))
        if splay:
            leg.apply_transform(_rot("z", -sx * splay) @ _rot("x", sz * splay))
        leg.apply_translation((cx, height / 2, cz))
        parts.append(PartMesh(name, leg))
    return parts


@FAMILIES.register("chair")
def chair(rng: np.random.Generator) -> ObjectSpec:
    """Four legs, a seat, a solid or slatted back, with or without arms."""
    w, d = rng.uniform(0.4, 0.6), rng.uniform(0.4, 0.58)
    seat_h, seat_t = rng.uniform(0.38, 0.5), rng.uniform(0.04, 0.08)
    leg_t = rng.uniform(0.03, 0.06)
    back_h = rng.uniform(0.3, 0.6)
    arms = bool(rng.random() < 0.5)
    slats = int(rng.integers(0, 4))  # 0: solid back
    round_legs = bool(rng.random() < 0.4)
    parts = _legs(rng, w, d, seat_h, leg_t, round_legs)
    parts.append(PartMesh("seat", _box((w, seat_t, d), (0, seat_h + seat_t / 2, -0.0))))
    top = seat_h + seat_t
    back_t = rng.uniform(0.03, 0.06)
    bz = -d / 2 + back_t / 2
    if slats == 0:
        parts.append(PartMesh("back", _box((w, back_h, back_t), (0, top + back_h / 2, bz))))
    else:
        rail_h = 0.25 * back_h
        pieces = [_box((w, rail_h, back_t), (0, top + back_h - rail_h / 2, bz))]
        for x in np.linspace(-w / 2 + leg_t / 2, w / 2 - leg_t / 2, slats + 2):
            pieces.append(_box((leg_t, back_h - rail_h, back_t), (x, top + (back_h - rail_h) / 2, bz)))
        parts.append(PartMesh("back", _merge(pieces)))
    if arms:
        arm_h = rng.uniform(0.15, 0.28)
        for name, sx in (("arm_left", -1), ("arm_right", 1)):
            x = sx * (w / 2 + 0.025)
            rest = _box((0.05, 0.04, d * 0.9), (x, top + arm_h, 0.0))
            post = _box((0.04, arm_h, 0.04), (x, top + arm_h / 2, d * 0.35))
            parts.append(PartMesh(name, _merge([rest, post])))
    return ObjectSpec("chair", parts, {"arms": arms, "slats": slats, "round_legs": round_legs})


@FAMILIES.register("table")
def table(rng: np.random.Generator) -> ObjectSpec:
    """A rectangular or round top on four legs or on a pedestal."""
    height = rng.uniform(0.55, 0.8)
    top_t = rng.uniform(0.03, 0.07)
    round_top = bool(rng.random() < 0.4)
    pedestal = bool(rng.random() < 0.35)
    w = rng.uniform(0.8, 1.4)
    d = w if round_top else rng.uniform(0.5, 0.9)
    parts: list[PartMesh] = []
    if round_top:
        parts.append(PartMesh("top", _cyl(w / 2, top_t, (0, height - top_t / 2, 0), 32)))
    else:
        parts.append(PartMesh("top", _box((w, top_t, d), (0, height - top_t / 2, 0))))
    leg_h = height - top_t
    if pedestal:
        col_r = rng.uniform(0.04, 0.08)
        parts.append(PartMesh("column", _cyl(col_r, leg_h, (0, leg_h / 2, 0))))
        parts.append(PartMesh("base", _cyl(rng.uniform(0.2, 0.3) * w, 0.04, (0, 0.02, 0), 32)))
    else:
        inset = 0.7 if round_top else 0.95
        parts += _legs(rng, w * inset, d * inset, leg_h, rng.uniform(0.04, 0.08), bool(rng.random() < 0.5))
    return ObjectSpec("table", parts, {"round_top": round_top, "pedestal": pedestal})


@FAMILIES.register("stool")
def stool(rng: np.random.Generator) -> ObjectSpec:
    """A round or square seat on three or four splayed legs, optionally with a foot ring."""
    height = rng.uniform(0.45, 0.8)
    r = rng.uniform(0.16, 0.24)
    square = bool(rng.random() < 0.3)
    n_legs = 4 if square else int(rng.integers(3, 5))
    seat_t = rng.uniform(0.04, 0.07)
    leg_t = rng.uniform(0.025, 0.045)
    splay = rng.uniform(0.0, 0.15)
    ring = bool(rng.random() < 0.5)
    parts = [
        PartMesh(
            "seat",
            _box((2 * r, seat_t, 2 * r), (0, height + seat_t / 2, 0))
            if square
            else _cyl(r, seat_t, (0, height + seat_t / 2, 0), 32),
        )
    ]
    for k in range(n_legs):
        ang = 2 * np.pi * k / n_legs + (np.pi / 4 if square else 0.0)
        leg = _cyl(leg_t / 2, height, (0, 0, 0), 10)
        leg.apply_transform(_rot("z", splay))
        leg.apply_transform(_rot("y", -ang))
        off = 0.75 * r
        leg.apply_translation((off * np.cos(ang), height / 2, off * np.sin(ang)))
        parts.append(PartMesh(f"leg_{k}", leg))
    if ring:
        ring_h = height * rng.uniform(0.3, 0.45)
        tor = creation.torus(
            major_radius=0.75 * r + splay * (height / 2 - ring_h) * 0.9,
            minor_radius=leg_t * 0.4,
            major_sections=32,
            minor_sections=8,
        )
        tor.apply_transform(_rot("x", np.pi / 2))
        tor.apply_translation((0, ring_h, 0))
        parts.append(PartMesh("foot_ring", tor))
    return ObjectSpec("stool", parts, {"legs": n_legs, "square": square, "ring": ring})


@FAMILIES.register("sofa")
def sofa(rng: np.random.Generator) -> ObjectSpec:
    """A base with one to three cushions, a back, zero or two arms, short feet."""
    w, d = rng.uniform(1.2, 2.0), rng.uniform(0.6, 0.9)
    base_h, base_y = rng.uniform(0.18, 0.3), rng.uniform(0.05, 0.12)
    back_h, back_t = rng.uniform(0.3, 0.5), rng.uniform(0.12, 0.22)
    arms = bool(rng.random() < 0.7)
    arm_w = rng.uniform(0.1, 0.2) if arms else 0.0
    n_cush = int(rng.integers(1, 4))
    parts = [PartMesh("base", _box((w, base_h, d), (0, base_y + base_h / 2, 0)))]
    top = base_y + base_h
    parts.append(
        PartMesh("back", _box((w, back_h + 0.12, back_t), (0, top + (back_h + 0.12) / 2 - 0.12, -d / 2 + back_t / 2)))
    )
    inner = w - 2 * arm_w
    cw = inner / n_cush
    cush_h = rng.uniform(0.08, 0.14)
    for k in range(n_cush):
        x = -inner / 2 + cw * (k + 0.5)
        parts.append(PartMesh(f"cushion_{k}", _box((cw * 0.96, cush_h, d - back_t), (x, top + cush_h / 2, back_t / 2))))
    if arms:
        arm_h = rng.uniform(0.15, 0.3)
        for name, sx in (("arm_left", -1), ("arm_right", 1)):
            parts.append(
                PartMesh(
                    name, _box((arm_w, arm_h + 0.05, d), (sx * (w / 2 - arm_w / 2), top + (arm_h + 0.05) / 2 - 0.05, 0))
                )
            )
    feet = [
        _box((0.05, base_y, 0.05), (sx * (w / 2 - 0.06), base_y / 2, sz * (d / 2 - 0.06)))
        for sx in (-1, 1)
        for sz in (-1, 1)
    ]
    parts.append(PartMesh("feet", _merge(feet)))
    return ObjectSpec("sofa", parts, {"arms": arms, "cushions": n_cush})


@FAMILIES.register("shelf")
def shelf(rng: np.random.Generator) -> ObjectSpec:
    """Two side panels, two to five boards, with or without a back panel."""
    w, d, h = rng.uniform(0.5, 1.0), rng.uniform(0.25, 0.4), rng.uniform(0.8, 1.8)
    t = rng.uniform(0.02, 0.04)
    n = int(rng.integers(2, 6))
    back = bool(rng.random() < 0.5)
    parts = [
        PartMesh("side_left", _box((t, h, d), (-w / 2 + t / 2, h / 2, 0))),
        PartMesh("side_right", _box((t, h, d), (w / 2 - t / 2, h / 2, 0))),
    ]
    for k, y in enumerate(np.linspace(t / 2, h - t / 2, n)):
        parts.append(PartMesh(f"board_{k}", _box((w - 2 * t, t, d), (0, y, 0))))
    if back:
        parts.append(PartMesh("back", _box((w - 2 * t, h, t / 2), (0, h / 2, -d / 2 + t / 4))))
    return ObjectSpec("shelf", parts, {"boards": n, "back": back})


@FAMILIES.register("lamp")
def lamp(rng: np.random.Generator) -> ObjectSpec:
    """A disc base, a straight or bent pole and a conical shade."""
    base_r, base_h = rng.uniform(0.1, 0.2), rng.uniform(0.02, 0.05)
    pole_h, pole_r = rng.uniform(0.4, 0.9), rng.uniform(0.01, 0.025)
    bent = bool(rng.random() < 0.4)
    parts = [PartMesh("base", _cyl(base_r, base_h, (0, base_h / 2, 0), 32))]
    top_y = base_h + pole_h
    if bent:
        arm_l = rng.uniform(0.15, 0.3)
        pole = _cyl(pole_r, pole_h, (0, base_h + pole_h / 2, 0), 12)
        arm = _cyl(pole_r, arm_l, (0, 0, 0), 12)
        arm.apply_transform(_rot("z", -np.pi / 2))
        arm.apply_translation((arm_l / 2, top_y, 0))
        parts.append(PartMesh("pole", _merge([pole, arm])))
        sx = arm_l
    else:
        parts.append(PartMesh("pole", _cyl(pole_r, pole_h, (0, base_h + pole_h / 2, 0), 12)))
        sx = 0.0
    shade_h = rng.uniform(0.15, 0.3)
    r_top, r_bot = rng.uniform(0.05, 0.12), rng.uniform(0.12, 0.25)
    shade = _frustum(r_bot, r_top, shade_h, 0.0, 32)
    shade.apply_translation((sx, top_y - 0.6 * shade_h, 0))
    parts.append(PartMesh("shade", shade))
    return ObjectSpec("lamp", parts, {"bent": bent})


@FAMILIES.register("mug")
def mug(rng: np.random.Generator) -> ObjectSpec:
    """A hollow cylindrical body with a bottom and a round or square handle."""
    r, h = rng.uniform(0.3, 0.45), rng.uniform(0.6, 1.1)
    wall = rng.uniform(0.03, 0.06)
    square = bool(rng.random() < 0.4)
    body = creation.annulus(r_min=r - wall, r_max=r, height=h, sections=40)
    body.apply_transform(_rot("x", np.pi / 2))
    body.apply_translation((0, h / 2, 0))
    bottom = _cyl(r - wall * 0.5, wall, (0, wall / 2, 0), 40)
    parts = [PartMesh("body", _merge([body, bottom]))]
    hh = rng.uniform(0.4, 0.7) * h
    ht = rng.uniform(0.05, 0.09)
    if square:
        reach = rng.uniform(0.15, 0.3)
        pieces = [
            _box((reach, ht, ht), (r + reach / 2 - wall, h / 2 + hh / 2 - ht / 2, 0)),
            _box((reach, ht, ht), (r + reach / 2 - wall, h / 2 - hh / 2 + ht / 2, 0)),
            _box((ht, hh, ht), (r + reach - wall, h / 2, 0)),
        ]
        handle = _merge(pieces)
    else:
        handle = creation.torus(major_radius=hh / 2, minor_radius=ht / 2, major_sections=32, minor_sections=10)
        handle.apply_translation((r, h / 2, 0))
    parts.append(PartMesh("handle", handle))
    return ObjectSpec("mug", parts, {"square_handle": square})


def family_names() -> list[str]:
    """Names of the registered families, sorted."""
    return FAMILIES.names()
