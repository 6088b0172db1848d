"""Mesh loading: clear errors naming the file."""

from __future__ import annotations

from pathlib import Path

import pytest
import trimesh

from miner_core.errors import InputError
from miner_core.io.meshes import load_mesh, save_mesh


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


def test_concurrent_writers_of_one_path_never_collide(tmp_path: Path) -> None:
    """Two runs reconstructing into the same folder once shared ``mesh.glb.tmp``: one renamed it away
    under the other (FileNotFoundError). Each writer now has a temporary file of its own."""
    from concurrent.futures import ThreadPoolExecutor

    target = tmp_path / "out" / "mesh.glb"
    meshes = [trimesh.creation.box(extents=(1.0, 1.0 + i, 1.0)) for i in range(2)]
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda i: save_mesh(meshes[i % 2], target), range(40)))
    extents = sorted(load_mesh(target).extents)
    assert extents in ([1.0, 1.0, 1.0], [1.0, 1.0, 2.0])
    assert [p.name for p in target.parent.iterdir()] == ["mesh.glb"]  # no temporary file left behind
