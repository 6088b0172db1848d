"""Registries: lookup by name, unknown names list the valid ones."""

from __future__ import annotations

import pytest

from miner_core.errors import UnknownNameError
from miner_core.features.weights import CHECKPOINTS
from miner_core.registry import Registry


def test_register_and_get() -> None:
    r: Registry[int] = Registry("thing")
    r.register("b")(2)
    r.register("a")(1)
    assert r.get("a") == 1 and r.names() == ["a", "b"] and "b" in r and len(r) == 2
    with pytest.raises(ValueError, match="twice"):
        r.register("a")(3)


def test_unknown_lists_valid_names() -> None:
    r: Registry[int] = Registry("clusterer")
    r.register("agglomerative")(1)
    with pytest.raises(UnknownNameError) as e:
        r.get("kmeans")
    assert str(e.value) == "unknown clusterer 'kmeans'; valid names: agglomerative"


def test_official_checkpoints() -> None:
    assert {"dino_vits8", "dino_vits16", "dino_vitb8", "dino_vitb16", "dinov2_vits14", "dinov2_vitb14"} <= set(
        CHECKPOINTS.names()
    )
    assert CHECKPOINTS.get("dino_vits8").url.endswith("dino_deitsmall8_pretrain.pth")
