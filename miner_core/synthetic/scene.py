"""Reading a synthetic world (``truth.json`` and the files it names) with validation.

Every problem is reported as :class:`~miner_core.errors.InputError` naming the file at fault.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ValidationError, model_validator

from miner_core.errors import InputError
from miner_core.geometry.cameras import Camera


class PartTruth(BaseModel):
    """A part of an instance: id (1-based, as in the part masks), name, anchor and bounding-box centre
    (object frame; they differ for a non-convex part, whose anchor is the surface point nearest the centre)."""

    id: int
    name: str
    anchor: list[float]
    center: list[float] | None = None
    faces: list[int] = []


class InstanceTruth(BaseModel):
    """A ground-truth instance: id, family, mesh path (relative to the world folder), parts."""

    id: int
    family: str
    mesh: str
    parts: list[PartTruth]
    parts_mesh: str | None = None
    variant: dict[str, object] = {}
    texture_mode: str | None = None


class ImageTruth(BaseModel):
    """One image: files, instance (None for junk) and its OpenCV world-to-camera camera."""

    file: str
    mask: str
    part_mask: str
    instance: int | None
    R: list[list[float]] | None
    t: list[float] | None
    K: list[list[float]] | None
    keypoints: list[list[float]] = []
    occluded_fraction: float = 0.0
    watermark: str | None = None

    @model_validator(mode="after")
    def _camera_iff_instance(self) -> ImageTruth:
        has_cam = self.R is not None and self.t is not None and self.K is not None
        if (self.instance is not None) != has_cam:
            raise ValueError(f"{self.file}: an object image needs R, t and K; a junk image has none")
        return self


class TruthFile(BaseModel):
    """The whole ``truth.json``."""

    images: list[ImageTruth]
    instances: list[InstanceTruth]
    config: dict[str, object] = {}
    version: int = 1


@dataclass
class Scene:
    """A loaded world: its folder, the validated truth, and the image size."""

    root: Path
    truth: TruthFile
    size: int

    def camera(self, image: ImageTruth) -> Camera:
        """The camera of an object image (OpenCV, world-to-camera, this image's pixel frame)."""
        if image.R is None or image.t is None or image.K is None:
            raise InputError(self.root / image.file, "junk image has no camera")
        return Camera(R=np.array(image.R), t=np.array(image.t), K=np.array(image.K), width=self.size, height=self.size)

    def images_of(self, instance_id: int) -> list[ImageTruth]:
        """Images that show ``instance_id``."""
        return [im for im in self.truth.images if im.instance == instance_id]

    def path(self, rel: str) -> Path:
        """Absolute path of a file named in truth.json."""
        return self.root / rel


def load_scene(root: str | Path) -> Scene:
    """Load and validate ``root/truth.json``; every file it names must exist."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(root, "not a folder")
    tpath = root / "truth.json"
    if not tpath.is_file():
        raise InputError(tpath, "missing: not a synthetic world folder (run `shapeminer synth` first)")
    try:
        truth = TruthFile.model_validate(json.loads(tpath.read_text()))
    except json.JSONDecodeError as e:
        raise InputError(tpath, f"not valid JSON ({e.msg} at line {e.lineno})") from None
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise InputError(tpath, f"invalid at {where}: {first['msg']}") from None
    ids = {inst.id for inst in truth.instances}
    for im in truth.images:
        if im.instance is not None and im.instance not in ids:
            raise InputError(tpath, f"{im.file} names unknown instance {im.instance}")
        for rel in (im.file, im.mask, im.part_mask):
            if not (root / rel).is_file():
                raise InputError(root / rel, "missing (named in truth.json)")
    for inst in truth.instances:
        for mesh_rel in (inst.mesh, inst.parts_mesh):
            if mesh_rel is not None and not (root / mesh_rel).is_file():
                raise InputError(root / mesh_rel, "missing (named in truth.json)")
    size = int(truth.config.get("size", 0) or 0)  # type: ignore[call-overload]
    if size <= 0:
        from PIL import Image

        with Image.open(root / truth.images[0].file) as img:
            size = img.width
    return Scene(root=root, truth=truth, size=size)
