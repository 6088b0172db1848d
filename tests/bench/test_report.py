"""Benchmark reports: the Markdown table holds every figure of every row."""

from __future__ import annotations

from miner_core.bench.runner import markdown


def test_markdown_rows_with_different_fields() -> None:
    result = {
        "machine": {"cpu": "x", "cpus": 2, "memory_gib": 1.0, "gpu": None, "torch": "t"},
        "when": "now",
        "summary": {"a": 1.5, "nested": {"grid": 2.0, "mlp": None}},
        "targets": {"a": "<= 2"},
        "instances": [{"id": 0, "f": 0.5, "extra": 3.0}, {"id": 1, "f": 0.25, "error": "bad"}],
    }
    md = markdown("demo", result)
    assert "| a | 1.5 | <= 2 |" in md and "grid: 2, mlp: None" in md
    assert "| id | f | extra | error |" in md
    assert "| 1 | 0.25 |  | bad |" in md
