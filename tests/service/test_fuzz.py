"""Property-based fuzzing of the API from its own OpenAPI spec (Schemathesis): for every operation,
generated valid and invalid requests never get a 500, and responses match their documented schema,
status codes and content types. The catalogue is the real mined one; writes are authorised (the run
launcher is a recorder, so no mining process starts)."""

from __future__ import annotations

from typing import Any

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

from tests.service.conftest import TOKEN, Mined
from tests.service.test_security import RecordingLauncher

OPERATIONS = ["GET /api/shapes", "GET /api/shapes/{shape_id}", "GET /api/shapes/{shape_id}/mesh.{fmt}",
              "GET /api/shapes/{shape_id}/thumbnail.png", "GET /api/shapes/{shape_id}/thumbnails/{frame}.png",
              "GET /api/shapes/{shape_id}/images/{image_id}/overlay.png", "GET /api/images/{image_id}/content",
              "GET /api/clusters/{cluster_id}", "GET /api/runs", "GET /api/runs/{name}", "GET /api/stats",
              "POST /api/shapes/{shape_id}/review", "POST /api/runs", "GET /healthz", "GET /readyz", "GET /metrics",
              "GET /", "GET /shapes/{shape_id}", "GET /ops", "GET /runs/{name}"]  # fmt: skip


@pytest.fixture
def api_schema(mined: Mined) -> Any:
    from miner_core.service.app import create_app

    # never at the cap: every valid request reaches the launcher
    app = create_app(mined.settings(api_token=TOKEN), launcher=RecordingLauncher(counting=False))
    return schemathesis.openapi.from_asgi("/openapi.json", app)


def test_spec_lists_every_operation(api_schema: Any) -> None:
    labels = sorted(r.ok().label for r in api_schema.get_all_operations())
    assert labels == sorted(OPERATIONS)


# operations without parameters have no invalid requests to generate
NO_PARAMETERS = {"GET /api/stats", "GET /healthz", "GET /readyz", "GET /metrics", "GET /ops"}
CASES = [(op, schemathesis.GenerationMode.POSITIVE) for op in OPERATIONS] + [
    (op, schemathesis.GenerationMode.NEGATIVE) for op in OPERATIONS if op not in NO_PARAMETERS
]


@pytest.mark.parametrize(("label", "mode"), CASES, ids=[f"{op}-{m.value}" for op, m in CASES])
def test_operation_conforms_to_its_spec(api_schema: Any, label: str, mode: schemathesis.GenerationMode) -> None:
    op = next(r.ok() for r in api_schema.get_all_operations() if r.ok().label == label)

    @given(case=op.as_strategy(generation_mode=mode))
    @settings(max_examples=12, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True,
              database=None)  # fmt: skip
    def check(case: schemathesis.Case) -> None:
        case.call_and_validate(headers={"Authorization": f"Bearer {TOKEN}"})

    check()
