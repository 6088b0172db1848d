"""Reference helpers shared by the backbone tests: HF -> official checkpoint layout, randomisation, errors."""

from __future__ import annotations

import re

import torch


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.float() - b.float()).abs().max() / b.float().abs().max())


def randomise(model: torch.nn.Module, seed: int) -> None:
    """Overwrite every parameter with seeded random values of a sensible scale."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=g)
            if name.endswith("lambda1"):
                p.copy_(0.5 + 0.5 * noise)
            elif p.ndim == 1 and "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.5 * noise)
            elif p.ndim == 1:
                p.copy_(0.3 * noise)
            elif name.endswith("weight"):  # Linear / Conv2d: fan-in scaled
                p.copy_(1.5 * noise / p[0].numel() ** 0.5)
            else:  # cls / position / mask tokens
                p.copy_(0.5 * noise)


def hf_to_official(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """HF ViTModel / Dinov2Model state dict -> official DINO / DINOv2 layout (q, k, v fused into qkv)."""
    out: dict[str, torch.Tensor] = {}
    qkv: dict[tuple[str, str], dict[str, torch.Tensor]] = {}
    fixed = {
        "embeddings.cls_token": "cls_token",
        "embeddings.mask_token": "mask_token",
        "embeddings.position_embeddings": "pos_embed",
        "embeddings.patch_embeddings.projection.weight": "patch_embed.proj.weight",
        "embeddings.patch_embeddings.projection.bias": "patch_embed.proj.bias",
        "layernorm.weight": "norm.weight",
        "layernorm.bias": "norm.bias",
    }
    per_layer = {
        "layernorm_before": "norm1",
        "layernorm_after": "norm2",
        "norm1": "norm1",
        "norm2": "norm2",
        "attention.o_proj": "attn.proj",
        "mlp.fc1": "mlp.fc1",
        "mlp.fc2": "mlp.fc2",
        "layer_scale1.lambda1": "ls1.gamma",
        "layer_scale2.lambda1": "ls2.gamma",
    }
    for key, value in sd.items():
        if key in fixed:
            out[fixed[key]] = value
            continue
        m = re.fullmatch(r"(?:encoder\.layer|layers)\.(\d+)\.(.+?)(?:\.(weight|bias))?", key)
        assert m is not None, key
        i, mod, kind = m.groups()
        qm = re.fullmatch(r"attention\.([qkv])_proj", mod)
        if qm is not None:
            qkv.setdefault((i, kind), {})[qm.group(1)] = value
        elif mod in per_layer:
            out[f"blocks.{i}.{per_layer[mod]}" + (f".{kind}" if kind else "")] = value
        else:
            raise AssertionError(f"unmapped HF key {key}")
    for (i, kind), parts in qkv.items():
        out[f"blocks.{i}.attn.qkv.{kind}"] = torch.cat([parts["q"], parts["k"], parts["v"]], dim=0)
    return out
