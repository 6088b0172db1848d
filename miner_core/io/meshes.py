"""Loading and saving triangle meshes through trimesh, with errors that name the file."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from miner_core.errors import InputError
from miner_core.io.atomic import atomic_path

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
    """Write ``mesh`` to ``path`` (format from the suffix) atomically (:func:`miner_core.io.atomic.atomic_path`: a
    temporary file of this writer's own, so two processes writing the same path never share one)."""
    p = Path(path)
    ext = p.suffix.lower().lstrip(".")
    if ext not in MESH_FORMATS:
        raise InputError(p, f"unsupported mesh format {ext!r}; use one of {', '.join(MESH_FORMATS)}")
    with atomic_path(p) as tmp:
        mesh.export(tmp, file_type=ext)
    return p


EXPORT_FORMATS = ("glb", "ply", "obj")


def encode_mesh(mesh: trimesh.Trimesh, fmt: str) -> bytes:
    """``mesh`` as the bytes of a GLB, PLY (binary) or OBJ file."""
    if fmt not in EXPORT_FORMATS:
        raise InputError("--format", f"must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    data = mesh.export(file_type=fmt)
    return data.encode() if isinstance(data, str) else bytes(data)


def decode_mesh(data: bytes, fmt: str, source: str = "mesh") -> trimesh.Trimesh:
    """The mesh in ``data`` (a GLB, PLY or OBJ file's bytes); InputError naming ``source`` when unreadable."""
    import io

    try:
        loaded = trimesh.load(io.BytesIO(data), file_type=fmt, force="mesh", process=False)
    except Exception as e:  # trimesh raises many kinds on corrupt data
        raise InputError(source, f"not a readable {fmt.upper()} mesh ({type(e).__name__}: {e})") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise InputError(source, "does not contain a triangle mesh")
    return loaded
