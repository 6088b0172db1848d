"""Field backends' settings (:class:`FieldConfig` per backend in :data:`FIELDS`) and how ReconConfig takes them."""

from __future__ import annotations

import json
from dataclasses import asdict, replace

import numpy as np
import pytest
import torch
import trimesh
from torch import nn

from miner_core.errors import InputError, UnknownNameError
from miner_core.recon.fields import FIELDS, FieldConfig, GridField, GridFieldConfig, MLPField, MLPFieldConfig
from miner_core.recon.optimize import BundleAdjustment, ReconConfig, reconstruct
from miner_core.render import silhouette
from tests.recon.test_reconstruct import face_views, ring


def short(field: FieldConfig) -> ReconConfig:
    """A 20-step run of ``field`` (64 rays of 8 samples)."""
    return ReconConfig(field=field, iters=20, rays=64, samples=8, patches=8, seed=1)


@pytest.fixture(scope="module")
def cube() -> tuple[list[np.ndarray], list]:
    """Masks of a 0.7-sided cube from the six face views and six oblique ones (64 x 64)."""
    box = trimesh.creation.box(extents=(0.7, 0.7, 0.7))
    cams = face_views() + ring(6, elevations=(-35.0, 35.0))
    return [silhouette(box.vertices, box.faces, c) for c in cams], cams


def widths(field: MLPField) -> list[tuple[int, int]]:
    return [(m.in_features, m.out_features) for m in field.net if isinstance(m, nn.Linear)]


class TestConfigs:
    def test_registry_holds_the_configs(self) -> None:
        assert FIELDS.names() == ["grid", "mlp"]
        assert FIELDS.get("grid") is GridFieldConfig and FIELDS.get("mlp") is MLPFieldConfig
        for name in FIELDS:
            assert FIELDS.get(name).name == name and issubclass(FIELDS.get(name), FieldConfig)

    def test_defaults_are_the_former_ones(self) -> None:
        assert GridFieldConfig() == GridFieldConfig(resolutions=(16, 32, 64), init_logit=-1.0, lr=0.05)
        assert MLPFieldConfig() == MLPFieldConfig(frequencies=10, hidden=128, layers=4, lr=5e-3)

    def test_grid_config_builds_its_field(self) -> None:
        f = GridFieldConfig().setup(1.5)
        assert isinstance(f, GridField) and f.bound == 1.5 and f.resolutions == (16, 32, 64)
        assert f.logits.shape == (1, 1, 16, 16, 16) and bool((f.logits == -1.0).all())
        g = GridFieldConfig(resolutions=(8, 12), init_logit=0.5).setup(2.0)
        assert g.resolutions == (8, 12) and g.logits.shape == (1, 1, 8, 8, 8) and bool((g.logits == 0.5).all())
        assert g.set_progress(1.0) and g.logits.shape == (1, 1, 12, 12, 12)

    def test_mlp_config_builds_its_field(self) -> None:
        f = MLPFieldConfig().setup(1.5)
        assert isinstance(f, MLPField) and f.bound == 1.5 and f.L == 10
        assert widths(f) == [(63, 128), (128, 128), (128, 128), (128, 128), (128, 1)]
        g = MLPFieldConfig(frequencies=4, hidden=16, layers=2).setup(1.0)
        assert g.L == 4 and widths(g) == [(27, 16), (16, 16), (16, 1)]

    @pytest.mark.parametrize("name", FIELDS.names())
    def test_backend_selects_its_config(self, name: str) -> None:
        cfg = ReconConfig(backend=name)
        assert cfg.backend == name and type(cfg.field) is FIELDS.get(name) and cfg.field == FIELDS.get(name)()
        given = ReconConfig(field={"grid": GridFieldConfig(lr=0.125), "mlp": MLPFieldConfig(lr=0.125)}[name])
        assert given.backend == name and given.field.lr == 0.125
        assert ReconConfig(backend=name, field=given.field).field is given.field

    def test_default_is_the_grid(self) -> None:
        cfg = ReconConfig()
        assert cfg.backend == "grid" and cfg.field == GridFieldConfig()
        assert replace(cfg, backend="mlp").field == MLPFieldConfig()  # a default field follows the backend
        assert replace(ReconConfig(backend="mlp"), iters=5).field == MLPFieldConfig()

    def test_bad_settings(self) -> None:
        with pytest.raises(UnknownNameError, match="valid names: grid, mlp"):
            ReconConfig(backend="nerf")
        with pytest.raises(InputError, match="backend 'mlp' with the settings of the 'grid' field"):
            ReconConfig(backend="mlp", field=GridFieldConfig(resolutions=(8, 16)))
        with pytest.raises(InputError, match="resolutions"):
            GridFieldConfig(resolutions=())
        with pytest.raises(InputError, match="resolutions"):
            GridFieldConfig(resolutions=(1, 8))
        with pytest.raises(InputError, match="layers"):
            MLPFieldConfig(layers=0)
        with pytest.raises(InputError, match="lr must be > 0"):
            MLPFieldConfig(lr=0.0)


class TestBundleAdjustment:
    @pytest.mark.parametrize(("name", "lr"), [("grid", 0.05), ("mlp", 5e-3)])
    def test_default_field_and_optimiser_as_before(self, cube: tuple[list, list], name: str, lr: float) -> None:
        """ReconConfig(backend=name) builds the same field, bit for bit, as the backend class with its
        defaults under the run's seed, and its optimiser with the former learning rate."""
        masks, cams = cube
        ba = BundleAdjustment(masks, cams, ReconConfig(backend=name, seed=4, device="cpu"), bound=0.8)
        torch.manual_seed(4)
        ref = {"grid": GridField, "mlp": MLPField}[name](0.8)
        assert type(ba.field) is type(ref)
        ours, theirs = ba.field.state_dict(), ref.state_dict()
        assert ours.keys() == theirs.keys()
        for k in ours:
            torch.testing.assert_close(ours[k], theirs[k], rtol=0, atol=0)
        assert [g["lr"] for g in ba.field_opt.param_groups] == [lr]

    def test_grid_config_reaches_the_run(self, cube: tuple[list, list]) -> None:
        masks, cams = cube
        cfg = short(GridFieldConfig(resolutions=(8, 16), init_logit=-0.5, lr=0.02))
        res = reconstruct(masks, cams, cfg)
        assert isinstance(res.field, GridField) and res.field.resolutions == (8, 16)
        assert res.field.logits.shape == (1, 1, 16, 16, 16)  # the last level of the schedule
        assert len(res.losses) == 20 and np.isfinite(res.losses).all()
        ba = BundleAdjustment(masks, cams, cfg)
        assert isinstance(ba.field, GridField)
        assert ba.field.logits.shape == (1, 1, 8, 8, 8) and bool((ba.field.logits == -0.5).all())
        ba.run()
        assert [g["lr"] for g in ba.field_opt.param_groups] == [0.02]  # also after the level change
        assert ba.result().losses == res.losses

    def test_mlp_config_reaches_the_run(self, cube: tuple[list, list]) -> None:
        masks, cams = cube
        cfg = short(MLPFieldConfig(frequencies=4, hidden=16, layers=2, lr=1e-3))
        res = reconstruct(masks, cams, cfg)
        assert isinstance(res.field, MLPField) and res.field.L == 4 and res.field.alpha == 4.0
        assert widths(res.field) == [(27, 16), (16, 16), (16, 1)]
        assert np.isfinite(res.losses).all()
        ba = BundleAdjustment(masks, cams, cfg)
        assert [g["lr"] for g in ba.field_opt.param_groups] == [1e-3]


class TestSettingsJson:
    @pytest.mark.parametrize(
        "cfg",
        [ReconConfig(), ReconConfig(backend="mlp"), ReconConfig(field=GridFieldConfig(resolutions=(8, 16)))],
        ids=["default", "mlp", "grid-8-16"],
    )
    def test_asdict_is_json_and_comes_back(self, cfg: ReconConfig) -> None:
        """The cluster report's ``settings`` (``asdict(cfg)``): JSON with the backend's name and its field
        settings, from which the same configuration is rebuilt."""
        d = json.loads(json.dumps(asdict(cfg)))
        assert d["backend"] == cfg.backend and d["field"] == json.loads(json.dumps(asdict(cfg.field)))
        assert "lr_field" not in d and "lr_mlp" not in d and d["field"]["lr"] == cfg.field.lr
        back = ReconConfig(**{**d, "field": FIELDS.get(d["backend"])(**d["field"])})
        assert back == cfg and back.field == cfg.field

    def test_grid_settings_in_json(self) -> None:
        d = json.loads(json.dumps(asdict(ReconConfig())))
        assert d["backend"] == "grid" and d["field"] == {"resolutions": [16, 32, 64], "init_logit": -1.0, "lr": 0.05}
