"""The command line as a user runs it: exit codes 0 / 1 / 2, one-line errors, JSON outputs."""

from __future__ import annotations

import inspect
import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import trimesh
import typer
from typer.testing import CliRunner

import flows.cli  # noqa: F401  (adds mine and demo to the app)
from miner_core.cli.app import app
from miner_core.io.meshes import save_mesh
from tests.cli.runner import run

COMMANDS = [
    "synth",
    "evaluate",
    "oracle",
    "doctor",
    "demo",
    "bench",
    "version",
    "reconstruct",
    "embed",
    "cluster",
    "db",
    "store",
    "shapes",
    "runs",
    "acquire",
    "serve",
]


@pytest.mark.parametrize("cmd", COMMANDS)
def test_help_on_every_command(cmd: str) -> None:
    r = run(cmd, "--help")
    assert r.returncode == 0 and "Usage" in r.stdout


def _commands(cmd: Any, path: list[str]) -> Iterator[tuple[list[str], Any]]:
    yield path, cmd
    for name, sub in getattr(cmd, "commands", {}).items():
        yield from _commands(sub, [*path, name])


def _plain(text: str) -> str:
    """Words only: whitespace and rich's box drawing collapsed to one space."""
    return re.sub(r"[\s│╭╮╰╯─]+", " ", text).strip()


def test_help_shows_every_summary_and_option_as_written() -> None:
    """Each command's summary is one line (rich keeps a docstring's line breaks in the command list) and its
    --help shows that summary and every option's help word for word: rich markup read `z = [max, mean, min]`
    as a tag and printed `z =  of`."""
    checked = 0
    for path, cmd in _commands(typer.main.get_command(app), []):
        summary = inspect.cleandoc(cmd.help or "").split("\n\n")[0]
        assert summary and "\n" not in summary, (path, summary)
        r = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "2000"})
        assert r.exit_code == 0, (path, r.output)
        shown = _plain(r.output)
        for text in [summary] + [p.help for p in cmd.params if getattr(p, "help", None)]:
            assert _plain(text.replace("\\[", "[")) in shown, (path, text)
            checked += 1
    assert checked > 100


def test_bad_usage_exits_2() -> None:
    assert run("nonsense").returncode == 2
    assert run("synth").returncode == 2  # --out missing
    r = run("synth", "--out", "x", "--shapes", "0")
    assert r.returncode == 2 and "shapes" in r.stderr


def test_failure_exits_1_with_one_line(tmp_path: Path) -> None:
    r = run("evaluate", "--pred", str(tmp_path / "a.ply"), "--gt", str(tmp_path / "b.ply"))
    assert r.returncode == 1
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and "a.ply: missing mesh file" in lines[0]
    r = run("oracle", "--scene", str(tmp_path))
    assert r.returncode == 1 and "truth.json: missing" in r.stderr
    r = run("synth", "--out", str(tmp_path / "w"), "--families", "chair,rocket")
    assert r.returncode == 1 and "unknown shape family 'rocket'" in r.stderr
    for cmd in (("shapes", "list"), ("doctor",)):  # a setting that does not validate: named by its variable
        r = run(*cmd, cwd=tmp_path, env={"SHAPEMINER_ACCEPT_MAX_LOSS": "abc"})
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 1 and len(lines) == 1, (cmd, r.stderr)
        assert lines[0].startswith("error: invalid settings: SHAPEMINER_ACCEPT_MAX_LOSS='abc': "), cmd


def test_evaluate_json(tmp_path: Path) -> None:
    gt = trimesh.creation.box(extents=(1.0, 0.5, 0.3))
    pred = gt.copy()
    pred.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 3, [1, 1, 0]))
    pred.apply_scale(1.7)
    save_mesh(gt, tmp_path / "gt.ply")
    save_mesh(pred, tmp_path / "pred.obj")
    r = run("evaluate", "--pred", str(tmp_path / "pred.obj"), "--gt", str(tmp_path / "gt.ply"), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["f1_at"]) == {"0.02", "0.05", "0.1"}
    assert out["f1"] == out["f1_at"]["0.05"] >= 0.99 and out["cd"] < 0.02
    r = run("evaluate", "--pred", str(tmp_path / "pred.obj"), "--gt", str(tmp_path / "gt.ply"), "--json", "--no-align")
    assert json.loads(r.stdout)["f1"] < 0.9


def test_synth_then_oracle(tmp_path: Path) -> None:
    w = tmp_path / "w"
    r = run("synth", "--out", str(w), "--shapes", "2", "--views", "4", "--size", "64", "--seed", "1", "--check")
    assert r.returncode == 0, r.stderr
    assert "wrote 8 images" in r.stdout and "median 1.0000" in r.stdout
    r = run("oracle", "--scene", str(w), "--resolution", "48", "--json", "--out", str(tmp_path / "hulls"))
    assert r.returncode == 0, r.stderr
    rows = json.loads(r.stdout)["instances"]
    assert len(rows) == 2 and all(Path(x["mesh"]).is_file() for x in rows)


def test_doctor(tmp_path: Path) -> None:
    env = {
        "SHAPEMINER_DATABASE_URL": f"sqlite:///{tmp_path}/c.db",
        "SHAPEMINER_STORE_URL": f"file://{tmp_path}/s",
        "SHAPEMINER_S3_SECRET_ACCESS_KEY": "sekrit",
        "SHAPEMINER_WEIGHTS_DIR": str(tmp_path),
    }
    r = run("doctor", env=env)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "sekrit" not in r.stdout and "database" in r.stdout and "reachable" in r.stdout
    out = " ".join(r.stdout.split())  # rich wraps long lines
    assert "shapeminer models fetch dinov2_vits14_focus" in out  # says what to do
    assert "model isnet-medium" in out and "AGPL-3.0" in out  # every model with its licence
    r = run("doctor", env={**env, "SHAPEMINER_DATABASE_URL": "postgresql+psycopg://postgres@127.0.0.1:1/test"})
    assert r.returncode == 1 and "FAIL database" in r.stdout
