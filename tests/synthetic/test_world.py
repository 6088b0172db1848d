"""The synthetic world against independent checks: ray casting for silhouettes and part anchors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh
from PIL import Image

from miner_core.errors import InputError, UnknownNameError
from miner_core.io.meshes import load_mesh
from miner_core.synthetic.checks import reprojection_check
from miner_core.synthetic.families import FAMILIES
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world
from tests.conftest import tree_bytes


class TestReprojection:
    def test_cameras_reproject_meshes_onto_masks(self, world_all_families: Scene) -> None:
        rc = reprojection_check(world_all_families)
        assert len(rc.ious) == len(FAMILIES) * 3
        assert rc.minimum >= 0.95, dict(zip(rc.files, rc.ious, strict=True))

    def test_layout_and_counts(self, world_all_families: Scene) -> None:
        t = world_all_families.truth
        assert len(t.images) == len(FAMILIES) * 3
        assert sorted({i.family for i in t.instances}) == FAMILIES.names()
        for im in t.images:
            img = Image.open(world_all_families.path(im.file))
            assert img.format == "JPEG" and img.size == (96, 96) and img.mode == "RGB"
            mask = np.asarray(Image.open(world_all_families.path(im.mask)))
            assert set(np.unique(mask)) <= {0, 255} and mask.any()
            parts = np.asarray(Image.open(world_all_families.path(im.part_mask)))
            n_parts = len(t.instances[im.instance].parts)  # type: ignore[index]
            assert parts.max() <= n_parts
            np.testing.assert_array_equal(parts > 0, mask > 0)  # every object pixel has a part
            # names carry no instance information
            assert Path(im.file).stem.startswith("img_")

    def test_meshes_normalised_and_parts_cover_faces(self, world_all_families: Scene) -> None:
        for inst in world_all_families.truth.instances:
            solid = load_mesh(world_all_families.path(inst.mesh))
            assert solid.is_watertight and solid.is_volume  # the union of the parts
            assert inst.parts_mesh is not None
            m = load_mesh(world_all_families.path(inst.parts_mesh))
            np.testing.assert_allclose(solid.bounds, m.bounds, atol=1e-6)
            lo, hi = m.bounds
            np.testing.assert_allclose((lo + hi) / 2, 0, atol=1e-9)
            assert np.max(hi - lo) == pytest.approx(1.0)
            assert inst.parts[0].faces[0] == 0 and inst.parts[-1].faces[1] == len(m.faces)
            for a, b in zip(inst.parts[:-1], inst.parts[1:], strict=True):
                assert a.faces[1] == b.faces[0]
            for p in inst.parts:  # the anchor lies within the part's bounding box
                sub = m.vertices[np.unique(m.faces[p.faces[0] : p.faces[1]])]
                assert np.all(np.asarray(p.anchor) >= sub.min(0) - 1e-9)
                assert np.all(np.asarray(p.anchor) <= sub.max(0) + 1e-9)


def _visible_by_raycast(scene: Scene) -> list[tuple[int, int, float, float, bool]]:
    """(image index, part id, u, v, on own part) for every anchor that no *other* part occludes."""
    out = []
    meshes = {i.id: load_mesh(scene.path(i.parts_mesh or "")) for i in scene.truth.instances}
    for n, im in enumerate(scene.truth.images):
        if im.instance is None:
            continue
        inst = scene.truth.instances[im.instance]
        mesh = meshes[im.instance]
        cam = scene.camera(im)
        parts = np.asarray(Image.open(scene.path(im.part_mask))).astype(int)
        for p in inst.parts:
            others = np.r_[0 : p.faces[0], p.faces[1] : len(mesh.faces)]
            anchor = np.asarray(p.anchor)
            d = anchor - cam.center
            dist = np.linalg.norm(d)
            if len(others):
                occ = trimesh.Trimesh(mesh.vertices, mesh.faces[others], process=False)
                locs, _, _ = occ.ray.intersects_location(cam.center[None], (d / dist)[None])
                if len(locs) and np.min(np.linalg.norm(locs - cam.center, axis=1)) < dist - 1e-9:
                    continue
            u, v = cam.project(anchor[None]).uv[0]
            j, i = round(u), round(v)
            if not (0 <= i < cam.height and 0 <= j < cam.width):
                continue
            own = bool(np.any(parts[max(i - 1, 0) : i + 2, max(j - 1, 0) : j + 2] == p.id))
            out.append((n, p.id, float(u), float(v), own))
    return out


class TestParts:
    def test_visible_anchors_fall_on_their_part(self, world_all_families: Scene) -> None:
        vis = _visible_by_raycast(world_all_families)
        assert len(vis) > 30
        bad = [v for v in vis if not v[4]]
        assert not bad, bad

    def test_keypoints_match_projected_anchors(self, world_all_families: Scene) -> None:
        sc = world_all_families
        for im in sc.truth.images:
            inst = sc.truth.instances[im.instance]  # type: ignore[index]
            uv = sc.camera(im).project(np.array([p.anchor for p in inst.parts])).uv
            kp = np.array(im.keypoints)
            np.testing.assert_allclose(kp[:, :2], uv, atol=1e-9)
            assert set(kp[:, 2]) <= {0.0, 1.0}


class TestDeterminism:
    def test_same_seed_same_bytes(self, tmp_path: Path) -> None:
        cfg = SynthConfig(shapes=2, views=2, size=48, seed=9, junk=0.5, occluders=0.5, watermarks=0.5)
        generate_world(cfg, tmp_path / "a")
        generate_world(cfg, tmp_path / "b")
        a, b = tree_bytes(tmp_path / "a"), tree_bytes(tmp_path / "b")
        assert a.keys() == b.keys() and len(a) == 1 + 2 * 2 + 3 * 6
        assert all(a[k] == b[k] for k in a)
        cfg.seed = 10
        generate_world(cfg, tmp_path / "c")
        assert tree_bytes(tmp_path / "c")["truth.json"] != a["truth.json"]


class TestOptions:
    def test_junk_occluders_watermarks(self, tmp_path: Path) -> None:
        cfg = SynthConfig(shapes=3, views=4, size=64, seed=1, junk=0.25, occluders=1.0, watermarks=1.0)
        s = generate_world(cfg, tmp_path)
        assert (s.n_object_images, s.n_junk, s.n_images) == (12, 3, 15)
        truth = json.loads((tmp_path / "truth.json").read_text())
        junk = [r for r in truth["images"] if r["instance"] is None]
        assert len(junk) == 3
        for r in junk:
            assert r["R"] is None and not np.asarray(Image.open(tmp_path / r["mask"])).any()
        objs = [r for r in truth["images"] if r["instance"] is not None]
        assert all(r["watermark"] for r in truth["images"])
        assert np.mean([r["occluded_fraction"] > 0 for r in objs]) > 0.5
        # an occluded mask is the unoccluded silhouette minus the occluder: check by re-projection
        rc = reprojection_check(load_scene(tmp_path), max_occlusion=1.0)
        occl = np.array([r["occluded_fraction"] for r in objs])
        np.testing.assert_allclose(rc.ious, 1 - occl, atol=0.05)

    def test_texture_modes(self, tmp_path: Path) -> None:
        generate_world(SynthConfig(shapes=1, views=2, size=64, seed=3, texture_mode="per-instance"), tmp_path / "i")
        generate_world(SynthConfig(shapes=1, views=2, size=64, seed=3, texture_mode="per-image"), tmp_path / "m")
        t = json.loads((tmp_path / "i" / "truth.json").read_text())
        assert t["instances"][0]["texture_mode"] == "per-instance"

        def object_color(root: Path) -> list[np.ndarray]:
            tr = json.loads((root / "truth.json").read_text())
            out = []
            for r in tr["images"]:
                img = np.asarray(Image.open(root / r["file"])).astype(float)
                m = np.asarray(Image.open(root / r["mask"])) > 0
                out.append(img[m].mean(0))
            return out

        ci, cm = object_color(tmp_path / "i"), object_color(tmp_path / "m")
        # same texture: mean object colours close (lighting differs); new textures: usually far apart
        assert np.linalg.norm(ci[0] - ci[1]) < np.linalg.norm(cm[0] - cm[1]) + 60

    def test_bad_options_name_the_flag(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match="--texture-mode"):
            generate_world(SynthConfig(texture_mode="plaid"), tmp_path)
        with pytest.raises(UnknownNameError, match="valid names: chair"):
            generate_world(SynthConfig(families=["spaceship"]), tmp_path)
        with pytest.raises(InputError, match="--shapes"):
            generate_world(SynthConfig(shapes=0), tmp_path)


class TestScene:
    def test_folder_without_truth(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match=r"truth\.json: missing"):
            load_scene(tmp_path)

    def test_malformed_truth(self, tmp_path: Path) -> None:
        (tmp_path / "truth.json").write_text("{not json")
        with pytest.raises(InputError, match="not valid JSON"):
            load_scene(tmp_path)
        (tmp_path / "truth.json").write_text(json.dumps({"images": [{"file": "x"}], "instances": []}))
        with pytest.raises(InputError, match=r"invalid at images\.0"):
            load_scene(tmp_path)

    def test_missing_file_named(self, tmp_path: Path) -> None:
        generate_world(SynthConfig(shapes=1, views=1, size=32), tmp_path)
        (tmp_path / "meshes" / "inst_00.ply").unlink()
        with pytest.raises(InputError, match=r"inst_00\.ply: missing"):
            load_scene(tmp_path)
