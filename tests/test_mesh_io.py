"""Mesh loading: clear errors naming the file."""

from __future__ import annotations

from pathlib import Path

import pytest
import trimesh

from miner_core.errors import InputError
from miner_core.mesh_io import load_mesh, save_mesh


def test_roundtrip(tmp_path: Path) -> None:
    box = trimesh.creation.box()
    for ext in ("ply", "obj", "glb"):
        p = save_mesh(box, tmp_path / f"b.{ext}")
        m = load_mesh(p)
        assert m.area == pytest.approx(box.area)
        assert not (tmp_path / f"b.{ext}.tmp").exists()


def test_missing(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"nope\.ply: missing mesh file"):
        load_mesh(tmp_path / "nope.ply")


def test_unreadable(tmp_path: Path) -> None:
    p = tmp_path / "junk.ply"
    p.write_bytes(b"\x00\x01 this is not a mesh \xff" * 10)
    with pytest.raises(InputError, match=r"junk\.ply: not a readable PLY mesh"):
        load_mesh(p)


def test_empty(tmp_path: Path) -> None:
    p = tmp_path / "empty.obj"
    p.write_text("# nothing here\n")
    with pytest.raises(InputError, match=r"empty\.obj: (empty mesh|does not contain|not a readable)"):
        load_mesh(p)


def test_unsupported_format(tmp_path: Path) -> None:
    p = tmp_path / "x.txt"
    p.write_text("hello")
    with pytest.raises(InputError, match="unsupported mesh format"):
        load_mesh(p)
