"""Loading and saving triangle meshes through trimesh, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from miner_core.errors import InputError

MESH_FORMATS = ("ply", "obj", "glb", "gltf", "stl", "off")


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """Load a mesh file (PLY, OBJ, GLB, STL, OFF); a scene is flattened into one mesh.

    Raises:
        InputError: the file is missing, not a readable mesh, or has no faces.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(p, "missing mesh file")
    ext = p.suffix.lower().lstrip(".")
    if ext not in MESH_FORMATS:
        raise InputError(p, f"unsupported mesh format {ext!r}; use one of {', '.join(MESH_FORMATS)}")
    try:
        loaded = trimesh.load(p, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds on corrupt files
        raise InputError(p, f"not a readable {ext.upper()} mesh ({type(e).__name__}: {e})") from None
    if not isinstance(loaded, trimesh.Trimesh):
        raise InputError(p, "does not contain a triangle mesh")
    if len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise InputError(p, "empty mesh (no faces)")
    if not np.all(np.isfinite(loaded.vertices)):
        raise InputError(p, "mesh has non-finite vertex coordinates")
    area = float(loaded.area)
    if not area > 0:
        raise InputError(p, "mesh has zero surface area")
    return loaded


def save_mesh(mesh: trimesh.Trimesh, path: str | Path) -> Path:
    """Write ``mesh`` to ``path`` (format from the suffix) atomically: temporary file, then rename."""
    p = Path(path)
    ext = p.suffix.lower().lstrip(".")
    if ext not in MESH_FORMATS:
        raise InputError(p, f"unsupported mesh format {ext!r}; use one of {', '.join(MESH_FORMATS)}")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    mesh.export(tmp, file_type=ext)
    tmp.replace(p)
    return p
