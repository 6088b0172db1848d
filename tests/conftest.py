"""Shared fixtures: small synthetic worlds written once per session."""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from miner_core.synthetic.families import FAMILIES
from miner_core.synthetic.scene import Scene, load_scene
from miner_core.synthetic.world import SynthConfig, generate_world

# The rigid-group merge (SHAPEMINER_MERGE_REGISTERED, on by default) matches every pair of a folder's images
# with SIFT: 5-8 s for each 36-image world the suite mines, where the renders never form a group. It is off
# for the suite's mining runs (and their subprocesses) and tested where it matters: tests/features/
# test_rigid_groups.py (the rule, exact tracks, the real photographs) and test_features_cli.py (the grouping
# with it on, through the CLI and its settings).
os.environ.setdefault("SHAPEMINER_MERGE_REGISTERED", "false")


@pytest.fixture(scope="session")
def world_all_families(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    """Every family once, 3 views each, 96 px, seed 5."""
    out = tmp_path_factory.mktemp("world_all")
    generate_world(SynthConfig(shapes=len(FAMILIES), views=3, size=96, seed=5), out)
    return load_scene(out)


@pytest.fixture(scope="session")
def world_oracle(tmp_path_factory: pytest.TempPathFactory) -> Scene:
    """Three instances with 8 views each at 96 px: enough views for a meaningful visual hull."""
    out = tmp_path_factory.mktemp("world_oracle")
    generate_world(SynthConfig(shapes=3, views=8, size=96, seed=2, families=["chair", "table", "stool"]), out)
    return load_scene(out)


def tree_bytes(root: Path) -> dict[str, bytes]:
    """Every file below ``root`` by relative path."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


PG_ADMIN_URL = "postgresql+psycopg://postgres@127.0.0.1:5432/test"


@pytest.fixture(scope="session")
def postgres_url() -> Iterator[str]:
    """A fresh PostgreSQL database on the local server (trust auth), dropped at the end of the session."""
    from miner_core.catalogue.db import scratch_database

    with scratch_database(PG_ADMIN_URL, "shapeminer_test") as url:
        yield url


@dataclass
class S3Endpoint:
    """A moto S3 server on loopback and the environment a client needs to reach it."""

    url: str
    server: Any

    def client(self) -> Any:
        import boto3

        return boto3.client(
            "s3", endpoint_url=self.url, region_name="us-east-1", aws_access_key_id="test", aws_secret_access_key="test"
        )


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[S3Endpoint]:
    """A real S3 endpoint over HTTP on 127.0.0.1 (moto's server mode), stopped at the end of the session."""
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield S3Endpoint(f"http://{host}:{port}", server)
    finally:
        server.stop()
