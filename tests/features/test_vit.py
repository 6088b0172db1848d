"""DINO / DINOv2 ViT backbones: equivalence with HuggingFace transformers, features, strides and loading.

Tiny random models only; every parameter (LayerNorms and layerscales included) is randomised so that a wrong
mapping cannot pass. Errors are max relative errors, max|a - b| / max|b|.
"""

from __future__ import annotations

import urllib.error
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
from transformers import Dinov2Config, Dinov2Model, ViTConfig, ViTModel

from miner_core.errors import InputError, UnknownNameError, WeightsMissingError
from miner_core.features.vit import (
    SPECS,
    ViTBackbone,
    ViTSpec,
    build_from_state_dict,
    load_backbone,
    param_count,
)
from miner_core.features.weights import CHECKPOINTS
from tests.features.hf_reference import hf_to_official, randomise, rel_err

TOL = 1e-4

# tiny DINO: 224 px / patch 16 -> stored grid 14 (as the real dino_vits16)
DINO_SPEC = ViTSpec("tiny_dino", "dino", patch_size=16, embed_dim=48, depth=3, num_heads=4, pos_grid=14)
# tiny DINOv2: stored grid 6 (HF image_size 84), so 224 px (grid 16) needs interpolation
DINOV2_SPEC = ViTSpec(
    "tiny_dinov2", "dinov2", patch_size=14, embed_dim=64, depth=3, num_heads=4, layerscale=True, pos_grid=6
)


def hf_layers(hf: torch.nn.Module) -> torch.nn.ModuleList:
    layers = hf.layers if isinstance(hf, ViTModel) else hf.encoder.layer
    assert isinstance(layers, torch.nn.ModuleList)
    return layers


def hf_run(hf: torch.nn.Module, x: torch.Tensor) -> Any:
    with torch.no_grad():
        if isinstance(hf, ViTModel):
            return hf(x, interpolate_pos_encoding=True, output_hidden_states=True, output_attentions=True)
        return hf(x, output_hidden_states=True, output_attentions=True)


@pytest.fixture(scope="module")
def hf_dino() -> ViTModel:
    cfg = ViTConfig(
        hidden_size=DINO_SPEC.embed_dim,
        num_hidden_layers=DINO_SPEC.depth,
        num_attention_heads=DINO_SPEC.num_heads,
        intermediate_size=DINO_SPEC.mlp_hidden,
        image_size=224,
        patch_size=DINO_SPEC.patch_size,
        qkv_bias=True,
        layer_norm_eps=1e-6,
        hidden_act="gelu",
        attn_implementation="eager",
    )
    model = ViTModel(cfg, add_pooling_layer=False).eval()
    randomise(model, seed=0)
    return model


@pytest.fixture(scope="module")
def hf_dinov2() -> Dinov2Model:
    cfg = Dinov2Config(
        hidden_size=DINOV2_SPEC.embed_dim,
        num_hidden_layers=DINOV2_SPEC.depth,
        num_attention_heads=DINOV2_SPEC.num_heads,
        mlp_ratio=4,
        image_size=DINOV2_SPEC.pos_grid * DINOV2_SPEC.patch_size,
        patch_size=DINOV2_SPEC.patch_size,
        layer_norm_eps=1e-6,
        hidden_act="gelu",
        attn_implementation="eager",
    )
    model = Dinov2Model(cfg).eval()
    randomise(model, seed=1)
    return model


@pytest.fixture(scope="module")
def dino(hf_dino: ViTModel, tmp_path_factory: pytest.TempPathFactory) -> ViTBackbone:
    path = tmp_path_factory.mktemp("dino") / "tiny_dino.pth"
    torch.save(hf_to_official(hf_dino.state_dict()), path)
    return load_backbone("dino_vits16", weights=path, spec=DINO_SPEC)


@pytest.fixture(scope="module")
def dinov2(hf_dinov2: Dinov2Model, tmp_path_factory: pytest.TempPathFactory) -> ViTBackbone:
    path = tmp_path_factory.mktemp("dinov2") / "tiny_dinov2.pth"
    torch.save(hf_to_official(hf_dinov2.state_dict()), path)
    return load_backbone("dinov2_vits14", weights=path, spec=DINOV2_SPEC)


@pytest.fixture(params=["dino", "dinov2"])
def pair(request: pytest.FixtureRequest) -> tuple[ViTBackbone, torch.nn.Module]:
    """(our model, HF reference) for each kind."""
    if request.param == "dino":
        return request.getfixturevalue("dino"), request.getfixturevalue("hf_dino")
    return request.getfixturevalue("dinov2"), request.getfixturevalue("hf_dinov2")


def images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    return torch.randn(b, 3, h, w, generator=torch.Generator().manual_seed(seed))


# sizes per kind: the stored grid, 224 px and a non-square size
SIZES = {"dino": [(224, 224), (160, 192)], "dinov2": [(84, 84), (224, 224), (154, 196)]}


class TestTokens:
    def test_smoke(self, dino: ViTBackbone) -> None:
        out = dino.tokens(images(2, 64, 96))
        assert out.shape == (2, 1 + 4 * 6, 48)
        assert out.dtype == torch.float32

    @pytest.mark.parametrize("size", [(224, 224), (160, 192)])
    def test_dino_matches_hf(self, dino: ViTBackbone, hf_dino: ViTModel, size: tuple[int, int]) -> None:
        x = images(2, *size)
        ref = hf_run(hf_dino, x).last_hidden_state
        out = dino.tokens(x)
        assert out.shape == ref.shape
        assert rel_err(out[:, 0], ref[:, 0]) < TOL
        assert rel_err(out[:, 1:], ref[:, 1:]) < TOL

    @pytest.mark.parametrize("size", SIZES["dinov2"])
    def test_dinov2_matches_hf(self, dinov2: ViTBackbone, hf_dinov2: Dinov2Model, size: tuple[int, int]) -> None:
        x = images(2, *size, seed=1)
        ref = hf_run(hf_dinov2, x).last_hidden_state
        out = dinov2.tokens(x)
        assert out.shape == ref.shape
        assert rel_err(out[:, 0], ref[:, 0]) < TOL
        assert rel_err(out[:, 1:], ref[:, 1:]) < TOL

    def test_batch_independent(self, dinov2: ViTBackbone) -> None:
        x = images(3, 56, 70, seed=2)
        together = dinov2.tokens(x)
        alone = torch.cat([dinov2.tokens(x[i : i + 1]) for i in range(3)])
        assert rel_err(together, alone) < TOL

    def test_forward_is_tokens(self, dino: ViTBackbone) -> None:
        x = images(1, 64, 64)
        assert torch.equal(dino(x), dino.tokens(x))

    @pytest.mark.parametrize("size", [(224, 220), (8, 64)])
    def test_bad_image_size(self, dino: ViTBackbone, size: tuple[int, int]) -> None:
        with pytest.raises(InputError, match="image size"):
            dino.tokens(images(1, *size))

    def test_bad_tensor(self, dino: ViTBackbone) -> None:
        with pytest.raises(InputError, match="images"):
            dino.tokens(torch.zeros(1, 1, 64, 64))
        with pytest.raises(InputError, match="images"):
            dino.tokens(torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


class TestClsFeatures:
    def test_smoke(self, dinov2: ViTBackbone) -> None:
        assert dinov2.cls_features(images(2, 84, 84)).shape == (2, 64)

    def test_matches_hf(self, pair: tuple[ViTBackbone, torch.nn.Module]) -> None:
        model, hf = pair
        x = images(2, 224, 224, seed=3)
        assert rel_err(model.cls_features(x), hf_run(hf, x).last_hidden_state[:, 0]) < TOL


class TestDenseFeatures:
    @pytest.mark.parametrize("facet", ["key", "query", "value", "token"])
    def test_shape(self, dino: ViTBackbone, facet: str) -> None:
        out = dino.dense_features(images(2, 64, 96), layer=1, facet=facet)
        assert out.shape == (2, 4, 6, 48)
        assert out.dtype == torch.float32

    @pytest.mark.parametrize("layer", [0, -1])
    @pytest.mark.parametrize("facet", ["key", "query", "value"])
    def test_qkv_match_hf(self, pair: tuple[ViTBackbone, torch.nn.Module], layer: int, facet: str) -> None:
        model, hf = pair
        h_px, w_px = (160, 192) if model.spec.kind == "dino" else (154, 196)
        x = images(2, h_px, w_px, seed=4)
        proj = getattr(hf_layers(hf)[layer].attention, {"key": "k_proj", "query": "q_proj", "value": "v_proj"}[facet])
        seen: list[torch.Tensor] = []
        handle = proj.register_forward_hook(lambda _m, _i, out: seen.append(out.detach()))
        try:
            hf_run(hf, x)
        finally:
            handle.remove()
        h, w = model.grid_size(h_px, w_px)
        ref = seen[0][:, 1:].reshape(2, h, w, -1)
        out = model.dense_features(x, layer=layer, facet=facet)
        assert out.shape == ref.shape == (2, h, w, model.spec.embed_dim)
        assert rel_err(out, ref) < TOL

    @pytest.mark.parametrize("layer", [0, 1, -1])
    def test_token_matches_hf_hidden_states(self, pair: tuple[ViTBackbone, torch.nn.Module], layer: int) -> None:
        model, hf = pair
        x = images(2, 224, 224, seed=5)
        hidden = hf_run(hf, x).hidden_states
        assert len(hidden) == model.spec.depth + 1
        h, w = model.grid_size(224, 224)
        ref = hidden[layer % model.spec.depth + 1][:, 1:].reshape(2, h, w, -1)
        assert rel_err(model.dense_features(x, layer=layer, facet="token"), ref) < TOL

    def test_row_major(self, dino: ViTBackbone) -> None:
        x = images(1, 64, 96)
        dense = dino.dense_features(x, layer=-1, facet="token")
        t, _ = dino._embed(x, None)
        for blk in dino.blocks:
            t = blk(t)
        assert torch.allclose(dense[0, 1, 2], t[0, 1 + 1 * 6 + 2], atol=1e-6)

    def test_unknown_facet(self, dino: ViTBackbone) -> None:
        with pytest.raises(UnknownNameError) as e:
            dino.dense_features(images(1, 64, 64), facet="attn")
        assert e.value.kind == "facet" and e.value.name == "attn"
        assert set(e.value.valid) == {"key", "query", "value", "token"}

    @pytest.mark.parametrize("layer", [3, -4, 100])
    def test_layer_out_of_range(self, dino: ViTBackbone, layer: int) -> None:
        with pytest.raises(InputError, match="layer"):
            dino.dense_features(images(1, 64, 64), layer=layer)


class TestClsSaliency:
    def test_smoke(self, dino: ViTBackbone) -> None:
        sal = dino.cls_saliency(images(2, 64, 96))
        assert sal.shape == (2, 4, 6)
        assert float(sal.min()) >= 0.0 and float(sal.max()) <= 1.0
        assert torch.allclose(sal.flatten(1).amin(1), torch.zeros(2))
        assert torch.allclose(sal.flatten(1).amax(1), torch.ones(2))

    @pytest.mark.parametrize("heads", [None, (0, 2, 3)])
    def test_matches_hf(self, pair: tuple[ViTBackbone, torch.nn.Module], heads: tuple[int, ...] | None) -> None:
        model, hf = pair
        sub = ViTBackbone(ViTSpec(**{**model.spec.__dict__, "saliency_heads": heads}))
        sub.load_state_dict(model.state_dict())
        sub.eval().requires_grad_(False)
        h_px, w_px = (160, 192) if model.spec.kind == "dino" else (154, 196)
        x = images(2, h_px, w_px, seed=6)
        attn = hf_run(hf, x).attentions[-1]  # (B, heads, N, N)
        idx = list(heads) if heads is not None else list(range(model.spec.num_heads))
        cls = attn[:, idx, 0, 1:].mean(dim=1)
        lo, hi = cls.min(dim=1, keepdim=True).values, cls.max(dim=1, keepdim=True).values
        h, w = model.grid_size(h_px, w_px)
        ref = ((cls - lo) / (hi - lo)).reshape(2, h, w)
        out = sub.cls_saliency(x)
        assert out.shape == (2, h, w)
        assert rel_err(out, ref) < TOL
        assert float(out.min()) >= 0.0 and float(out.max()) <= 1.0

    def test_vits8_heads(self) -> None:
        assert SPECS["dino_vits8"].saliency_heads == (0, 2, 4, 5)


class TestStride:
    def test_stride_equal_patch_is_default(self, dino: ViTBackbone) -> None:
        x = images(1, 64, 96)
        assert torch.equal(dino.tokens(x, stride=16), dino.tokens(x))
        assert torch.equal(dino.cls_saliency(x, stride=16), dino.cls_saliency(x))

    @pytest.mark.parametrize("size", [(64, 96), (72, 88)])
    def test_half_stride_shapes(self, dino: ViTBackbone, size: tuple[int, int]) -> None:
        x = images(2, *size)
        h, w = (size[0] - 16) // 8 + 1, (size[1] - 16) // 8 + 1
        assert dino.grid_size(*size, stride=8) == (h, w)
        assert dino.tokens(x, stride=8).shape == (2, 1 + h * w, 48)
        assert dino.dense_features(x, facet="key", stride=8).shape == (2, h, w, 48)
        assert dino.cls_saliency(x, stride=8).shape == (2, h, w)

    def test_strided_patches_contain_default(self, dinov2: ViTBackbone) -> None:
        x = images(2, 84, 112)
        default = dinov2.embed_patches(x)
        strided = dinov2.embed_patches(x, stride=7)
        assert strided.shape == (2, 11, 15, 64)
        assert rel_err(strided[:, ::2, ::2], default) < 1e-6

    def test_strided_pos_embed_is_interpolated_to_strided_grid(self, dino: ViTBackbone) -> None:
        pos = dino.interpolate_pos_embed(*dino.grid_size(64, 96, stride=8))
        assert pos.shape == (1, 1 + 7 * 11, 48)
        assert dino.interpolate_pos_embed(14, 14) is dino.pos_embed

    @pytest.mark.parametrize("stride", [3, 0, 32])
    def test_bad_stride(self, dino: ViTBackbone, stride: int) -> None:
        with pytest.raises(InputError, match="stride"):
            dino.tokens(images(1, 64, 64), stride=stride)

    def test_size_not_multiple_of_stride(self, dino: ViTBackbone) -> None:
        with pytest.raises(InputError, match="image size"):
            dino.tokens(images(1, 64, 68), stride=8)
        assert dino.tokens(images(1, 64, 72), stride=8).shape[1] == 1 + 7 * 8


class TestGridSize:
    def test_values(self, dinov2: ViTBackbone) -> None:
        assert dinov2.grid_size(224, 224) == (16, 16)
        assert dinov2.grid_size(154, 196) == (11, 14)
        assert dinov2.grid_size(224, 224, stride=7) == (31, 31)

    def test_bad(self, dinov2: ViTBackbone) -> None:
        with pytest.raises(InputError, match="image size"):
            dinov2.grid_size(225, 224)


def closed_form_params(s: ViTSpec) -> int:
    d, p, hidden = s.embed_dim, s.patch_size, int(s.embed_dim * s.mlp_ratio)
    ln = 2 * d
    attn = (d * 3 * d + 3 * d) + (d * d + d)
    mlp = (d * hidden + hidden) + (hidden * d + d)
    ls = 2 * d if s.layerscale else 0
    embed = d * 3 * p * p + d  # patch conv
    tokens = d + (1 + s.pos_grid**2) * d + (d if s.kind == "dinov2" else 0)  # cls, pos, mask
    return embed + tokens + s.depth * (2 * ln + attn + mlp + ls) + ln


class TestSpecs:
    def test_names_match_checkpoints(self) -> None:
        assert set(SPECS) == set(CHECKPOINTS.names())

    @pytest.mark.parametrize("name", sorted(SPECS))
    def test_param_counts(self, name: str) -> None:
        spec = SPECS[name]
        with torch.device("meta"):
            model = ViTBackbone(spec)
        n = sum(p.numel() for p in model.parameters())
        assert n == closed_form_params(spec) == param_count(spec)

    def test_real_sizes(self) -> None:
        s, b = SPECS["dino_vits16"], SPECS["dino_vitb16"]
        assert (s.embed_dim, s.depth, s.num_heads, b.embed_dim, b.depth, b.num_heads) == (384, 12, 6, 768, 12, 12)
        assert SPECS["dinov2_vits14"].pos_grid == 37 and SPECS["dino_vits8"].pos_grid == 28
        assert round(param_count(s) / 1e6, 1) == 21.7 and round(param_count(b) / 1e6, 1) == 85.8

    def test_official_key_layout(self) -> None:
        with torch.device("meta"):
            keys = set(ViTBackbone(SPECS["dinov2_vits14"]).state_dict())
        for k in ("cls_token", "pos_embed", "mask_token", "patch_embed.proj.weight", "blocks.11.attn.qkv.bias"):
            assert k in keys
        assert {"blocks.0.ls1.gamma", "blocks.0.ls2.gamma", "norm.weight", "blocks.0.mlp.fc2.bias"} <= keys
        with torch.device("meta"):
            dino_keys = set(ViTBackbone(SPECS["dino_vits16"]).state_dict())
        assert "mask_token" not in dino_keys and not any(".ls" in k for k in dino_keys)

    def test_real_spec_builds_strictly(self) -> None:
        model = ViTBackbone(SPECS["dino_vits16"])
        loaded = build_from_state_dict(SPECS["dino_vits16"], model.state_dict())
        assert not loaded.training and not any(p.requires_grad for p in loaded.parameters())
        assert loaded.tokens(images(1, 32, 48)).shape == (1, 7, 384)


@pytest.fixture
def hub_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty torch hub folder under tmp_path (TORCH_HOME and torch.hub.set_dir, both undone afterwards)."""
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "torch"))
    monkeypatch.setattr(torch.hub, "_hub_dir", None)
    hub = tmp_path / "torch" / "hub"
    torch.hub.set_dir(str(hub))
    return hub


@pytest.fixture
def tiny_sd() -> dict[str, torch.Tensor]:
    torch.manual_seed(0)
    return ViTBackbone(DINO_SPEC).state_dict()


class TestLoadBackbone:
    def test_explicit_file(self, tmp_path: Path, tiny_sd: dict[str, torch.Tensor]) -> None:
        path = tmp_path / "w.pth"
        torch.save(tiny_sd, path)
        model = load_backbone("dino_vits16", weights=path, spec=DINO_SPEC)
        assert not model.training and not any(p.requires_grad for p in model.parameters())
        assert all(torch.equal(v, tiny_sd[k]) for k, v in model.state_dict().items())

    @pytest.mark.parametrize(
        "wrap",
        [
            lambda sd: {"teacher": {f"backbone.{k}": v for k, v in sd.items()} | {"head.mlp.0.weight": torch.ones(2)}},
            lambda sd: {"student": {f"module.backbone.{k}": v for k, v in sd.items()}, "epoch": 3},
            lambda sd: {"model": sd},
            lambda sd: {"state_dict": {f"module.{k}": v for k, v in sd.items()}},
        ],
        ids=["teacher", "student", "model", "state_dict"],
    )
    def test_wrapped(
        self, tmp_path: Path, tiny_sd: dict[str, torch.Tensor], wrap: Callable[[dict[str, Any]], dict[str, Any]]
    ) -> None:
        path = tmp_path / "ck.pth"
        torch.save(wrap(tiny_sd), path)
        model = load_backbone("dino_vits16", weights=path, spec=DINO_SPEC)
        assert torch.equal(model.pos_embed, tiny_sd["pos_embed"])

    def test_missing_key(self, tmp_path: Path, tiny_sd: dict[str, torch.Tensor]) -> None:
        path = tmp_path / "broken.pth"
        del tiny_sd["blocks.1.attn.qkv.weight"]
        torch.save(tiny_sd, path)
        with pytest.raises(InputError, match=r"missing keys: blocks\.1\.attn\.qkv\.weight") as e:
            load_backbone("dino_vits16", weights=path, spec=DINO_SPEC)
        assert e.value.source == str(path)

    def test_unexpected_key_and_shape(self, tmp_path: Path, tiny_sd: dict[str, torch.Tensor]) -> None:
        path = tmp_path / "odd.pth"
        tiny_sd["blocks.0.ls1.gamma"] = torch.ones(48)
        tiny_sd["pos_embed"] = torch.zeros(1, 5, 48)
        torch.save(tiny_sd, path)
        with pytest.raises(InputError, match=r"unexpected keys: blocks\.0\.ls1\.gamma.*pos_embed") as e:
            load_backbone("dino_vits16", weights=path, spec=DINO_SPEC)
        assert str(path) in str(e.value)

    def test_real_spec_rejects_tiny_checkpoint(self, tmp_path: Path, tiny_sd: dict[str, torch.Tensor]) -> None:
        path = tmp_path / "tiny.pth"
        torch.save(tiny_sd, path)
        with pytest.raises(InputError, match="shape mismatches"):
            load_backbone("dino_vits16", weights=path)

    def test_unreadable_file(self, tmp_path: Path) -> None:
        path = tmp_path / "junk.pth"
        path.write_bytes(b"not a checkpoint")
        with pytest.raises(InputError, match="cannot read"):
            load_backbone("dino_vits16", weights=path, spec=DINO_SPEC)

    def test_explicit_missing_file(self, tmp_path: Path) -> None:
        path = tmp_path / "nope.pth"
        with pytest.raises(WeightsMissingError, match=r"nope\.pth"):
            load_backbone("dino_vits16", weights=path)

    def test_no_weights_no_download(self, tmp_path: Path, hub_dir: Path) -> None:
        wdir = tmp_path / "weights"
        with pytest.raises(WeightsMissingError) as e:
            load_backbone("dino_vits8", weights_dir=wdir, allow_download=False)
        msg = str(e.value)
        assert CHECKPOINTS.get("dino_vits8").filename in msg and str(wdir) in msg

    def test_weights_dir(self, tmp_path: Path, hub_dir: Path, tiny_sd: dict[str, torch.Tensor]) -> None:
        wdir = tmp_path / "weights"
        wdir.mkdir()
        torch.save(tiny_sd, wdir / CHECKPOINTS.get("dino_vits16").filename)
        model = load_backbone("dino_vits16", weights_dir=wdir, allow_download=False, spec=DINO_SPEC)
        assert torch.equal(model.cls_token, tiny_sd["cls_token"])

    def test_hub_cache(self, tmp_path: Path, hub_dir: Path, tiny_sd: dict[str, torch.Tensor]) -> None:
        ckdir = hub_dir / "checkpoints"
        ckdir.mkdir(parents=True)
        torch.save(tiny_sd, ckdir / CHECKPOINTS.get("dino_vits16").filename)
        model = load_backbone("dino_vits16", weights_dir=tmp_path / "weights", allow_download=False, spec=DINO_SPEC)
        assert torch.equal(model.pos_embed, tiny_sd["pos_embed"])

    def test_download_failure_is_weights_missing(
        self, tmp_path: Path, hub_dir: Path, monkeypatch: pytest.MonkeyPatch
    ) -> None:
        calls: list[dict[str, Any]] = []

        def offline(url: str, **kwargs: Any) -> Any:
            calls.append({"url": url, **kwargs})
            raise urllib.error.URLError("offline")

        monkeypatch.setattr(torch.hub, "load_state_dict_from_url", offline)
        wdir = tmp_path / "weights"
        with pytest.raises(WeightsMissingError) as e:
            load_backbone("dinov2_vits14", weights_dir=wdir, allow_download=True)
        ck = CHECKPOINTS.get("dinov2_vits14")
        assert ck.filename in str(e.value) and str(wdir) in str(e.value) and "offline" in str(e.value)
        assert isinstance(e.value.__cause__, urllib.error.URLError)
        assert calls[0]["url"] == ck.url and calls[0]["file_name"] == ck.filename
        assert calls[0]["map_location"] == "cpu"

    def test_download_success(self, tmp_path: Path, hub_dir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        sd = ViTBackbone(DINOV2_SPEC).state_dict()
        monkeypatch.setattr(torch.hub, "load_state_dict_from_url", lambda url, **kw: sd)
        model = load_backbone("dinov2_vits14", weights_dir=tmp_path / "w", spec=DINOV2_SPEC)
        assert torch.equal(model.mask_token, sd["mask_token"])

    def test_unknown_name(self) -> None:
        with pytest.raises(UnknownNameError) as e:
            load_backbone("dino_vitz99")
        assert "dino_vits8" in e.value.valid


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
class TestCuda:
    def test_half_close_to_float(self, dinov2: ViTBackbone, hf_dinov2: Dinov2Model) -> None:
        x = images(2, 224, 224, seed=7)
        ref = hf_run(hf_dinov2, x).last_hidden_state
        gpu = ViTBackbone(DINOV2_SPEC)
        gpu.load_state_dict(dinov2.state_dict())
        gpu = gpu.eval().to("cuda")
        full = gpu.tokens(x.cuda(), half=False).cpu()
        half = gpu.tokens(x.cuda()).cpu()
        assert half.dtype == torch.float32
        assert rel_err(full, ref) < 1e-3
        assert rel_err(half, ref) < 2e-2
        dense = gpu.dense_features(x.cuda(), facet="key")
        assert dense.dtype == torch.float32 and dense.is_cuda
