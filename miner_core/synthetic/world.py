"""The synthetic world: image collections of procedural objects with full ground truth.

``generate_world(SynthConfig(...), out_dir)`` writes::

    out_dir/images/img_NNNN.jpg    RGB photos (shuffled: names carry no instance information)
    out_dir/masks/img_NNNN.png     object silhouette, 255 = object (visible pixels, after occluders)
    out_dir/parts/img_NNNN.png     part id per pixel, 0 = background (ids as in truth.json)
    out_dir/meshes/inst_NN.ply     ground-truth shape per instance: the watertight union of its parts
                                   (bbox centre at origin, longest side 1); metrics use this one
    out_dir/meshes/inst_NN_parts.ply  the same object as its parts concatenated, part by part
    out_dir/truth.json             cameras, instance per image, parts and anchors (see below)

``truth.json``: ``{"images": [{"file", "mask", "part_mask", "instance" (null for junk), "R", "t", "K",
"keypoints": [[u, v, visible], ...] (one per part of the instance, in part order), "occluded_fraction",
"watermark"}], "instances": [{"id", "family", "mesh", "parts_mesh", "variant",
"parts": [{"id", "name", "anchor", "center", "faces"}]}],
"config": {...}}``. Cameras are OpenCV world-to-camera (``x_cam = R x + t``, pixel ``K x_cam / z``) in the
image's pixel frame with pixel centres at integers (:mod:`miner_core.geometry.cameras`). World frame: y up.
Part anchors are the centres of the parts' bounding boxes (object frame), or for a non-convex part (a
ring, a slatted back) the surface point nearest to that centre; an anchor's keypoint is
visible when its projection falls on its own part's pixels (within one pixel). Each part also records
``"faces": [start, end)``, its range of faces in ``parts_mesh`` (faces are stored part by part).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray
from PIL import Image

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera, intrinsics, look_at
from miner_core.render.rasterize import rasterize
from miner_core.render.shading import face_normals, lambert
from miner_core.synthetic import appearance
from miner_core.synthetic.families import FAMILIES, ObjectSpec

TEXTURE_MODES = ("per-image", "per-instance", "mixed")


@dataclass
class SynthConfig:
    """Options of the synthetic world (each is a ``shapeminer synth`` flag).

    Attributes:
        shapes: number of object instances N.
        views: images per instance K (N x K object images).
        size: square image side in pixels.
        seed: seed of every random draw; the same seed gives identical bytes.
        families: family names to draw from (cycled so that several families appear); all when empty.
        texture_mode: per-image (new texture each image), per-instance, or mixed (each instance one of them).
        junk: junk images (no object) as a fraction of the N x K object images.
        occluders: probability that an object image gets an occluder in front of the object.
        watermarks: probability that an image gets a watermark text overlay.
        elevation_deg: camera elevation range in degrees (above the horizon).
        fov_deg: horizontal field-of-view range in degrees (sets the focal length).
        roll_deg: maximum absolute camera roll in degrees.
        jpeg_quality: JPEG quality of the images.
    """

    shapes: int = 6
    views: int = 5
    size: int = 128
    seed: int = 0
    families: list[str] = field(default_factory=list)
    texture_mode: str = "per-image"
    junk: float = 0.0
    occluders: float = 0.0
    watermarks: float = 0.0
    elevation_deg: tuple[float, float] = (5.0, 50.0)
    fov_deg: tuple[float, float] = (30.0, 55.0)
    roll_deg: float = 8.0
    jpeg_quality: int = 92

    def validate(self) -> None:
        """Raise InputError naming the option at fault."""
        if self.shapes < 1:
            raise InputError("--shapes", f"must be at least 1, got {self.shapes}")
        if self.views < 1:
            raise InputError("--views", f"must be at least 1, got {self.views}")
        if not 16 <= self.size <= 4096:
            raise InputError("--size", f"must be between 16 and 4096 pixels, got {self.size}")
        if self.texture_mode not in TEXTURE_MODES:
            raise InputError("--texture-mode", f"must be one of {', '.join(TEXTURE_MODES)}, got {self.texture_mode!r}")
        for name, v in (("--junk", self.junk), ("--occluders", self.occluders), ("--watermarks", self.watermarks)):
            if not 0.0 <= v <= (10.0 if name == "--junk" else 1.0):
                raise InputError(name, f"out of range: {v}")
        for fam in self.families:
            FAMILIES.get(fam)  # raises with the valid names


@dataclass
class Instance:
    """A normalised ground-truth object: the mesh, the part id of each face, and the part table."""

    id: int
    family: str
    mesh: trimesh.Trimesh  # the parts concatenated, faces part by part (rendering, part labels)
    solid: trimesh.Trimesh  # the watertight union of the parts: the shape's ground truth for metrics
    face_part: NDArray[np.int64]
    part_names: list[str]
    anchors: NDArray[np.float64]  # (P, 3), row k belongs to part id k + 1
    variant: dict[str, Any]

    def face_ranges(self) -> list[tuple[int, int]]:
        """``[start, end)`` face index range of each part in the mesh (parts are stored in id order)."""
        ends = np.cumsum(np.bincount(self.face_part, minlength=len(self.part_names) + 1)[1:])
        starts = np.concatenate([[0], ends[:-1]])
        return [(int(a), int(b)) for a, b in zip(starts, ends, strict=True)]


@dataclass
class WorldSummary:
    """What :func:`generate_world` wrote."""

    out_dir: Path
    n_images: int
    n_object_images: int
    n_junk: int
    instances: list[dict[str, Any]]


def part_anchor(mesh: trimesh.Trimesh) -> NDArray[np.float64]:
    """The 3D keypoint of a part: its bounding-box centre when the part is (nearly) convex, else the
    point of its surface nearest to that centre (a ring's centre lies in its hole, not on the part)."""
    c = (mesh.bounds[0] + mesh.bounds[1]) / 2.0
    hull = mesh.convex_hull
    if hull.volume > 0 and mesh.volume / hull.volume > 0.9 and hull.contains(c[None])[0]:
        return np.asarray(c)
    closest, _, _ = trimesh.proximity.closest_point(mesh, c[None])
    return np.asarray(closest[0])


def part_center(inst: Instance, p: int) -> NDArray[np.float64]:
    """(3,) the centre of part ``p``'s (0-based) bounding box in the normalised object frame."""
    a, b = inst.face_ranges()[p]
    v = np.asarray(inst.mesh.vertices)[np.asarray(inst.mesh.faces)[a:b].ravel()]
    return np.asarray((v.min(0) + v.max(0)) / 2.0)


def build_instance(spec: ObjectSpec, instance_id: int) -> Instance:
    """Concatenate an object's parts and normalise it: bbox centre at the origin, longest side 1."""
    meshes = [p.mesh for p in spec.parts]
    mesh = trimesh.util.concatenate(meshes)
    assert isinstance(mesh, trimesh.Trimesh)
    lo, hi = mesh.bounds
    center, scale = (lo + hi) / 2.0, 1.0 / float(np.max(hi - lo))
    mesh.apply_translation(-center)
    mesh.apply_scale(scale)
    face_part = np.concatenate([np.full(len(m.faces), k + 1, dtype=np.int64) for k, m in enumerate(meshes)])
    pieces = [piece for m in meshes for piece in m.split(only_watertight=False)]
    solid = trimesh.boolean.union(pieces, engine="manifold")
    solid.apply_translation(-center)
    solid.apply_scale(scale)
    anchors = np.stack([(part_anchor(m) - center) * scale for m in meshes])
    return Instance(
        instance_id, spec.family, mesh, solid, face_part, [p.name for p in spec.parts], anchors, spec.variant
    )


def sample_camera(rng: np.random.Generator, cfg: SynthConfig, radius: float) -> Camera:
    """A random perspective camera looking at the origin from azimuth U[0, 360), the configured elevation
    and field of view, at a distance that keeps a sphere of ``radius`` in view, with a small roll."""
    az = rng.uniform(0, 2 * np.pi)
    el = np.radians(rng.uniform(*cfg.elevation_deg))
    fov = np.radians(rng.uniform(*cfg.fov_deg))
    dist = radius / np.sin(fov / 2) * rng.uniform(1.05, 1.3)
    eye = dist * np.array([np.cos(el) * np.sin(az), np.sin(el), np.cos(el) * np.cos(az)])
    target = rng.uniform(-0.04, 0.04, size=3)
    R, _ = look_at(eye, target)
    roll = np.radians(rng.uniform(-cfg.roll_deg, cfg.roll_deg))
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    focal = (cfg.size / 2) / np.tan(fov / 2)
    return Camera(R=R, t=-R @ eye, K=intrinsics(focal, cfg.size, cfg.size), width=cfg.size, height=cfg.size)


def _anchor_keypoints(inst: Instance, cam: Camera, parts: NDArray[np.int64]) -> list[list[float]]:
    proj = cam.project(inst.anchors)
    out = []
    H, W = parts.shape
    for k, (u, v) in enumerate(proj.uv):
        vis = 0.0
        if proj.depth[k] > 0 and -0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5:
            j, i = round(float(u)), round(float(v))
            win = parts[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2]
            vis = float(np.any(win == k + 1))
        out.append([float(u), float(v), vis])
    return out


def render_object_image(
    inst: Instance, cam: Camera, textures: list[appearance.PartTexture], rng: np.random.Generator, cfg: SynthConfig
) -> tuple[NDArray[np.uint8], NDArray[np.bool_], NDArray[np.uint8]]:
    """Render one photo of ``inst``: returns RGB (H, W, 3) uint8, mask (H, W) bool, part ids (H, W) uint8."""
    V, F = np.asarray(inst.mesh.vertices), np.asarray(inst.mesh.faces)
    raster = rasterize(V, F, cam)
    hit = raster.mask
    pts = raster.interpolate(V, F)[hit]
    fpart = inst.face_part[raster.face[hit]]
    albedo = np.zeros((len(pts), 3))
    for k, tex in enumerate(textures):
        sel = fpart == k + 1
        if np.any(sel):
            albedo[sel] = tex.evaluate(pts[sel])
    to_light = cam.R.T @ np.array([rng.uniform(-0.8, 0.8), rng.uniform(-1.0, 0.2), -1.0])
    to_light /= np.linalg.norm(to_light)
    shade = lambert(raster, face_normals(V, F), cam, to_light, ambient=float(rng.uniform(0.2, 0.45)))[hit]
    img = appearance.random_background(rng, cfg.size).astype(np.float64) / 255.0
    color = albedo * shade[:, None] * rng.uniform(0.85, 1.15)
    img[hit] = np.clip(color + rng.normal(0, 0.015, size=color.shape), 0, 1)
    parts = np.zeros(hit.shape, np.uint8)
    parts[hit] = fpart.astype(np.uint8)
    return (img * 255).round().astype(np.uint8), hit, parts


def _write_png(path: Path, arr: NDArray[np.uint8]) -> None:
    Image.fromarray(arr).save(path, format="PNG", optimize=False)


@dataclass
class _DrawnInstance:
    """An instance as :func:`generate_world` drew it: the object, its texture mode (``per-image`` or
    ``per-instance``, ``mixed`` already resolved) and the textures drawn for it from the shape stream."""

    inst: Instance
    texture_mode: str
    textures: list[appearance.PartTexture]


@dataclass
class _Photo:
    """One image job's pixels (RGB, visible-object mask, part ids) and its truth fields after ``part_mask``
    (``instance``, ``R``, ``t``, ``K``, ``keypoints``, ``occluded_fraction``)."""

    img: NDArray[np.uint8]
    mask: NDArray[np.bool_]
    parts: NDArray[np.uint8]
    fields: dict[str, Any]


def _make_folders(out: Path) -> None:
    for sub in ("images", "masks", "parts", "meshes"):
        (out / sub).mkdir(parents=True, exist_ok=True)


def _spawn_seeds(
    cfg: SynthConfig,
) -> tuple[np.random.SeedSequence, np.random.SeedSequence, list[np.random.SeedSequence]]:
    """The seed streams of a world: the shapes, the image order, then one per image job (objects, then junk)."""
    root = np.random.SeedSequence(cfg.seed)
    shape_seq, order_seq, *image_seqs = root.spawn(
        2 + cfg.shapes * cfg.views + round(cfg.junk * cfg.shapes * cfg.views)
    )
    return shape_seq, order_seq, image_seqs


def _draw_instances(cfg: SynthConfig, shape_rng: np.random.Generator, out: Path) -> list[_DrawnInstance]:
    """Draw the ``cfg.shapes`` instances from ``shape_rng`` (family order, then per instance: the object,
    the texture mode when mixed, the textures) and write each one's meshes."""
    fams = cfg.families or FAMILIES.names()
    fam_order = list(shape_rng.permutation(fams))
    drawn: list[_DrawnInstance] = []
    for i in range(cfg.shapes):
        fam = str(fam_order[i % len(fam_order)])
        inst = build_instance(FAMILIES.get(fam)(shape_rng), i)
        mode = cfg.texture_mode
        if mode == "mixed":
            mode = str(shape_rng.choice(["per-image", "per-instance"]))
        textures = [appearance.random_texture(shape_rng) for _ in inst.part_names]
        drawn.append(_DrawnInstance(inst, mode, textures))
        inst.solid.export(out / "meshes" / f"inst_{i:02d}.ply", file_type="ply")
        inst.mesh.export(out / "meshes" / f"inst_{i:02d}_parts.ply", file_type="ply")
    return drawn


def _occlude(
    rng: np.random.Generator,
    cfg: SynthConfig,
    img: NDArray[np.uint8],
    mask: NDArray[np.bool_],
    parts: NDArray[np.uint8],
) -> tuple[NDArray[np.bool_], float]:
    """With probability ``cfg.occluders`` paint an occluder over ``img`` and clear it from ``parts`` (both in
    place); returns the visible mask and the fraction of the object's pixels the occluder hid."""
    visible_before = int(mask.sum())
    occluded = 0.0
    if rng.random() < cfg.occluders:
        occ = appearance.random_occluder(rng, cfg.size, mask)
        img[occ] = np.array([int(255 * c) for c in appearance.random_color(rng)], np.uint8)
        occluded = float((mask & occ).sum() / max(visible_before, 1))
        mask = mask & ~occ
        parts[occ] = 0
    return mask, occluded


def _object_photo(drawn: _DrawnInstance, rng: np.random.Generator, cfg: SynthConfig) -> _Photo:
    """A photo of ``drawn``'s instance: camera, textures (when per-image), render, occluder, keypoints."""
    inst = drawn.inst
    radius = 0.5 * float(np.linalg.norm(inst.mesh.extents))
    cam = sample_camera(rng, cfg, radius)
    tex = drawn.textures
    if drawn.texture_mode == "per-image":
        tex = [appearance.random_texture(rng) for _ in inst.part_names]
    img, mask, parts = render_object_image(inst, cam, tex, rng, cfg)
    mask, occluded = _occlude(rng, cfg, img, mask, parts)
    fields: dict[str, Any] = {
        "instance": inst.id,
        **cam.to_json(),
        "keypoints": _anchor_keypoints(inst, cam, parts.astype(np.int64)),
        "occluded_fraction": occluded,
    }
    return _Photo(img, mask, parts, fields)


def _junk_photo(rng: np.random.Generator, cfg: SynthConfig) -> _Photo:
    """A junk image: background clutter, no object."""
    img = appearance.random_background(rng, cfg.size)
    mask = np.zeros((cfg.size, cfg.size), bool)
    parts = np.zeros((cfg.size, cfg.size), np.uint8)
    fields: dict[str, Any] = {
        "instance": None,
        "R": None,
        "t": None,
        "K": None,
        "keypoints": [],
        "occluded_fraction": 0.0,
    }
    return _Photo(img, mask, parts, fields)


def _image_job(
    out: Path, name: str, drawn: _DrawnInstance | None, rng: np.random.Generator, cfg: SynthConfig
) -> dict[str, Any]:
    """Make one image (of ``drawn``'s instance, or junk when None), maybe watermark it, write its JPEG, mask
    and part mask as ``name``; returns its truth record."""
    rec: dict[str, Any] = {
        "file": f"images/{name}.jpg",
        "mask": f"masks/{name}.png",
        "part_mask": f"parts/{name}.png",
    }
    photo = _object_photo(drawn, rng, cfg) if drawn is not None else _junk_photo(rng, cfg)
    rec.update(photo.fields)
    rec["watermark"] = appearance.draw_watermark(rng, photo.img) if rng.random() < cfg.watermarks else None
    Image.fromarray(photo.img).save(out / rec["file"], format="JPEG", quality=cfg.jpeg_quality)
    _write_png(out / rec["mask"], (photo.mask * 255).astype(np.uint8))
    _write_png(out / rec["part_mask"], photo.parts)
    return rec


def _instance_json(drawn: _DrawnInstance) -> dict[str, Any]:
    """An instance's entry of ``truth.json``."""
    inst = drawn.inst
    return {
        "id": inst.id,
        "family": inst.family,
        "mesh": f"meshes/inst_{inst.id:02d}.ply",
        "parts_mesh": f"meshes/inst_{inst.id:02d}_parts.ply",
        "variant": inst.variant,
        "texture_mode": drawn.texture_mode,
        "parts": [
            {
                "id": p + 1,
                "name": n,
                "anchor": inst.anchors[p].tolist(),
                "center": part_center(inst, p).tolist(),
                "faces": list(inst.face_ranges()[p]),
            }
            for p, n in enumerate(inst.part_names)
        ],
    }


def _write_truth(
    out: Path, cfg: SynthConfig, records: list[dict[str, Any] | None], inst_json: list[dict[str, Any]]
) -> None:
    """Write ``truth.json`` atomically (through ``truth.json.tmp``)."""
    cfg_json = asdict(cfg)
    truth = {"version": 1, "config": cfg_json, "images": records, "instances": inst_json}
    tmp = out / "truth.json.tmp"
    tmp.write_text(json.dumps(truth, indent=1))
    tmp.replace(out / "truth.json")


def generate_world(
    cfg: SynthConfig, out_dir: str | Path, progress: Callable[[int, int], None] | None = None
) -> WorldSummary:
    """Generate and write a synthetic world (layout in the module docstring).

    Args:
        cfg: the options; validated first.
        out_dir: target folder (created; existing files of the same names are overwritten).
        progress: called as ``progress(done, total)`` after each image.
    """
    cfg.validate()
    out = Path(out_dir)
    _make_folders(out)
    shape_seq, order_seq, image_seqs = _spawn_seeds(cfg)
    drawn = _draw_instances(cfg, np.random.default_rng(shape_seq), out)

    n_obj = cfg.shapes * cfg.views
    n_junk = len(image_seqs) - n_obj
    total = n_obj + n_junk
    order = np.random.default_rng(order_seq).permutation(total)  # job k is written as img_{order[k]}
    records: list[dict[str, Any] | None] = [None] * total
    for k in range(total):
        rng = np.random.default_rng(image_seqs[k])
        inst = drawn[k // cfg.views] if k < n_obj else None
        records[order[k]] = _image_job(out, f"img_{order[k]:04d}", inst, rng, cfg)
        if progress:
            progress(k + 1, total)

    inst_json = [_instance_json(d) for d in drawn]
    _write_truth(out, cfg, records, inst_json)
    return WorldSummary(out, total, n_obj, n_junk, inst_json)
