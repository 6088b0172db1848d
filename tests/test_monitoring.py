"""The monitoring of the compose stack stays true to the service: Prometheus' configuration, alert rules and
their unit tests through ``promtool`` (check config, check rules, test rules); the Grafana dashboard's
structure and queries; every metric the dashboard and the alerts use is one of the metric contract below
*and* one the service's real ``GET /metrics`` exposes; the compose services that run them.

``promtool``: ``$SHAPEMINER_PROMTOOL``, else the one on ``PATH``. Without it those tests skip, unless
SHAPEMINER_REQUIRE_PROMTOOL=1 (CI: ``.ci/run`` extracts it from Debian's prometheus package)."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.requirements import need

ROOT = Path(__file__).parents[1]
PROMETHEUS_DIR = ROOT / "deploy" / "prometheus"
PROMETHEUS_YML = PROMETHEUS_DIR / "prometheus.yml"
ALERTS = PROMETHEUS_DIR / "alerts.yml"
ALERTS_TEST = PROMETHEUS_DIR / "alerts_test.yml"
GRAFANA_DIR = ROOT / "deploy" / "grafana"
DATASOURCE = GRAFANA_DIR / "provisioning" / "datasources" / "prometheus.yml"
DASHBOARD_PROVIDER = GRAFANA_DIR / "provisioning" / "dashboards" / "shapeminer.yml"
DASHBOARD = GRAFANA_DIR / "dashboards" / "shapeminer.json"
COMPOSE = ROOT / "docker" / "compose.yaml"
PUBLISH = "${SHAPEMINER_PUBLISH_ADDR:-127.0.0.1}"

PROMTOOL = os.environ.get("SHAPEMINER_PROMTOOL") or shutil.which("promtool")

# --- the metric contract of GET /metrics (miner_core/service/metrics.py), computed from the catalogue at each
# scrape; the windowed histograms cover the runs started in the last 30 days, so their counts can go down
GAUGES = {
    "shapeminer_catalogue_up",
    "shapeminer_runs",
    "shapeminer_runs_in_flight",
    "shapeminer_prompt_runs",
    "shapeminer_prompt_last_run",
    "shapeminer_prompt_last_run_start_timestamp_seconds",
    "shapeminer_prompt_scheduled",
    "shapeminer_prompt_acceptance_ratio",
    "shapeminer_prompt_acceptance_ratio_baseline",
    "shapeminer_prompt_images",
    "shapeminer_prompt_shapes",
    "shapeminer_prompt_shapes_accepted",
    "shapeminer_acquired_images",
    "shapeminer_shapes",
    "shapeminer_shapes_accepted",
}
WINDOW_HISTOGRAMS = {
    "shapeminer_stage_duration_seconds",
    "shapeminer_reconstruction_seconds",
    "shapeminer_run_duration_seconds",
}
HISTOGRAMS = WINDOW_HISTOGRAMS | {"shapeminer_http_request_duration_seconds"}
CONTRACT = GAUGES | HISTOGRAMS

_METRIC = re.compile(r"(?<![A-Za-z0-9_:])shapeminer_[a-z_]+")
_HISTOGRAM_SUFFIX = re.compile(r"_(bucket|sum|count)$")


def _need(ok: bool, reason: str) -> None:
    need(ok, reason, "SHAPEMINER_REQUIRE_PROMTOOL")


@pytest.fixture(scope="module")
def promtool() -> str:
    _need(PROMTOOL is not None, "promtool is not installed (set SHAPEMINER_PROMTOOL, or see .ci/run)")
    assert PROMTOOL is not None
    _need(Path(PROMTOOL).is_file() and os.access(PROMTOOL, os.X_OK), f"promtool {PROMTOOL} is not an executable")
    return PROMTOOL


def _run(promtool: str, *args: str, cwd: Path = ROOT) -> str:
    proc = subprocess.run([promtool, *args], cwd=cwd, capture_output=True, text=True, timeout=300)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"promtool {' '.join(args)} exited {proc.returncode}:\n{out}"
    return out


def metric_names(text: str) -> set[str]:
    """The ``shapeminer_*`` metric names in a PromQL expression (or template), a histogram's ``_bucket``,
    ``_sum`` and ``_count`` series named by the histogram."""
    names = set()
    for name in _METRIC.findall(text):
        base = _HISTOGRAM_SUFFIX.sub("", name)
        names.add(base if base != name and base in HISTOGRAMS else name)
    return names


def _dashboard() -> dict[str, Any]:
    return dict(json.loads(DASHBOARD.read_text()))


def _panels(dash: dict[str, Any]) -> Iterator[dict[str, Any]]:
    for p in dash["panels"]:
        yield p
        yield from p.get("panels", [])  # the panels of a collapsed row


def _dashboard_exprs() -> list[tuple[str, str]]:
    """(where, PromQL) of every query of the dashboard: the panels' targets and the template variables'."""
    dash = _dashboard()
    out = [(f"panel {p['id']} {t['refId']}", t["expr"]) for p in _panels(dash) for t in p.get("targets", [])]
    for var in dash["templating"]["list"]:
        query = var.get("query")
        out.append((f"variable {var['name']}", query["query"] if isinstance(query, dict) else query))
    return out


def _rules() -> list[dict[str, Any]]:
    return [r for g in yaml.safe_load(ALERTS.read_text())["groups"] for r in g["rules"]]


def _compose() -> dict[str, Any]:
    return dict(yaml.safe_load(COMPOSE.read_text()))


# --------------------------------------------------------------------------------------------- Prometheus


def test_prometheus_config_scrapes_the_service_and_loads_the_alerts() -> None:
    cfg = yaml.safe_load(PROMETHEUS_YML.read_text())
    assert cfg["global"]["evaluation_interval"] == "30s"
    # relative to the config file: deploy/prometheus/alerts.yml here, /etc/prometheus/alerts.yml in the container
    assert cfg["rule_files"] == ["alerts.yml"]
    (job,) = cfg["scrape_configs"]
    assert job["job_name"] == "shapeminer" and job["metrics_path"] == "/metrics"
    assert job["scrape_interval"] == "15s"
    assert [t for sc in job["static_configs"] for t in sc["targets"]] == ["api:8000"]
    # the compose service it scrapes listens there
    api = _compose()["services"]["api"]
    assert api["command"][api["command"].index("--port") + 1] == "8000"


def test_promtool_check_config(promtool: str) -> None:
    out = _run(promtool, "check", "config", str(PROMETHEUS_YML.relative_to(ROOT)))
    assert "SUCCESS" in out and "1 rule files found" in out, out


def test_promtool_check_rules(promtool: str) -> None:
    out = _run(promtool, "check", "rules", str(ALERTS.relative_to(ROOT)))
    assert f"SUCCESS: {len(_rules())} rules found" in out, out


def test_promtool_alert_unit_tests_pass(promtool: str) -> None:
    out = _run(promtool, "test", "rules", ALERTS_TEST.name, cwd=PROMETHEUS_DIR)
    assert "SUCCESS" in out and "FAILED" not in out, out


def test_every_alert_is_labelled_named_and_unit_tested_both_ways() -> None:
    """Each rule is an alert with a severity, a summary and a description; those on per-prompt series name the
    prompt; alerts_test.yml makes each one fire somewhere and stay quiet somewhere."""
    rules = _rules()
    names = [r["alert"] for r in rules]
    assert {"ShapeMinerRunFailed", "ShapeMinerRunCrashed", "ShapeMinerScheduledPromptMissed",
            "ShapeMinerScheduledPromptNeverRan", "ShapeMinerAcceptanceDrop", "ShapeMinerCatalogueDown",
            "ShapeMinerTargetDown"} == set(names)  # fmt: skip
    assert len(names) == len(set(names))
    for r in rules:
        assert r["labels"]["severity"] in ("warning", "critical"), r["alert"]
        assert r["annotations"]["summary"] and r["annotations"]["description"], r["alert"]
        if any(n.startswith("shapeminer_prompt_") for n in metric_names(r["expr"])):
            for key in ("summary", "description"):
                assert "{{ $labels.prompt }}" in r["annotations"][key], (r["alert"], key)
    assert {r["alert"]: r["for"] for r in rules}["ShapeMinerScheduledPromptNeverRan"] == "26h"
    tests = yaml.safe_load(ALERTS_TEST.read_text())
    assert tests["rule_files"] == ["alerts.yml"]
    fired: set[str] = set()
    quiet: set[str] = set()
    for case in tests["tests"]:
        for check in case["alert_rule_test"]:
            (fired if check.get("exp_alerts") else quiet).add(check["alertname"])
            for alert in check.get("exp_alerts") or []:
                assert alert["exp_annotations"], (case["name"], check["alertname"])  # templates checked too
    assert fired == set(names), set(names) - fired
    assert quiet == set(names), set(names) - quiet


# ---------------------------------------------------------------------------------------------- Grafana


def test_grafana_provisioning_points_at_prometheus_and_the_dashboards() -> None:
    (ds,) = yaml.safe_load(DATASOURCE.read_text())["datasources"]
    assert ds["uid"] == "prometheus" and ds["type"] == "prometheus" and ds["url"] == "http://prometheus:9090"
    (provider,) = yaml.safe_load(DASHBOARD_PROVIDER.read_text())["providers"]
    assert provider["type"] == "file" and provider["options"]["path"] == "/var/lib/grafana/dashboards"
    grafana = _compose()["services"]["grafana"]
    mounts = {m.split(":")[1]: m.split(":")[0] for m in grafana["volumes"]}
    assert mounts["/var/lib/grafana/dashboards"] == "../deploy/grafana/dashboards"
    assert mounts["/etc/grafana/provisioning"] == "../deploy/grafana/provisioning"
    # the alert list filters on the data source by name
    alertlists = [p for p in _panels(_dashboard()) if p["type"] == "alertlist"]
    assert alertlists and all(p["options"]["datasource"] == ds["name"] for p in alertlists)


def test_dashboard_structure() -> None:
    dash = _dashboard()
    assert dash["uid"] == "shapeminer-ops" and dash["schemaVersion"] == 39
    panels = list(_panels(dash))
    ids = [p["id"] for p in panels]
    assert len(ids) == len(set(ids)), ids
    for p in panels:
        if p["type"] == "row":
            continue
        assert p["datasource"]["uid"] == "prometheus", p["title"]
        for t in p.get("targets", []):
            assert t["datasource"]["uid"] == "prometheus", (p["title"], t["refId"])
            assert t["expr"].strip(), (p["title"], t["refId"])
    types = {p["type"] for p in panels}
    assert {"stat", "timeseries", "table", "alertlist"} <= types, types
    (var,) = dash["templating"]["list"]
    query = var["query"]["query"] if isinstance(var["query"], dict) else var["query"]
    assert var["name"] == "prompt" and var["datasource"]["uid"] == "prometheus"
    assert query == "label_values(shapeminer_prompt_runs, prompt)"
    # the panels the operators asked for, by the metric each one reads
    exprs = [e for _, e in _dashboard_exprs()]
    assert any("shapeminer_prompt_last_run{" in e and "== 1" in e for e in exprs)
    assert any("time() - shapeminer_prompt_last_run_start_timestamp_seconds" in e for e in exprs)
    for histogram, by in (("shapeminer_stage_duration_seconds", "stage"),
                          ("shapeminer_reconstruction_seconds", "device")):  # fmt: skip
        for q in ("0.5", "0.9"):
            assert f"histogram_quantile({q}, sum by ({by}, le) ({histogram}_bucket))" in exprs, (histogram, q)
    assert any(e.startswith("histogram_quantile(0.95, sum by (route, le)") for e in exprs)
    # every per-prompt panel follows the prompt variable
    for where, e in _dashboard_exprs():
        for name in metric_names(e):
            if name.startswith("shapeminer_prompt_") and not where.startswith("variable"):
                assert f'{name}{{prompt=~"$prompt"}}' in e, (where, e)


def test_window_histograms_are_read_without_rate() -> None:
    """The 30-day histograms are recomputed at each scrape (their counts go down as runs age out): rate() or
    increase() over them would read each drop as a counter reset."""
    for where, e in _dashboard_exprs() + [(r["alert"], r["expr"]) for r in _rules()]:
        if metric_names(e) & WINDOW_HISTOGRAMS:
            assert not re.search(r"\b(rate|irate|increase)\(", e), (where, e)


def test_dashboard_queries_are_valid_promql(promtool: str, tmp_path: Path) -> None:
    """Every dashboard query, its variables replaced, parses as PromQL (as recording rules for promtool)."""
    rules = []
    for i, (where, e) in enumerate(_dashboard_exprs()):
        expr = e.replace("$__rate_interval", "1m").replace("$prompt", ".*")
        if expr.startswith("label_values("):  # a Grafana function, not PromQL: its metric selector parses
            expr = expr.removeprefix("label_values(").rsplit(",", 1)[0]
        assert "$" not in expr, (where, e)
        rules.append({"record": f"dashboard:query_{i}", "expr": expr})
    path = tmp_path / "dashboard_rules.yml"
    path.write_text(yaml.safe_dump({"groups": [{"name": "dashboard", "rules": rules}]}))
    out = _run(promtool, "check", "rules", str(path))
    assert f"SUCCESS: {len(rules)} rules found" in out, out


# ----------------------------------------------------------------------------------------- metric contract


def _used_metrics() -> dict[str, set[str]]:
    """metric name -> where the dashboard or an alert uses it (expressions and annotation templates)."""
    used: dict[str, set[str]] = {}
    for where, e in _dashboard_exprs():
        for name in metric_names(e):
            used.setdefault(name, set()).add(where)
    for r in _rules():
        for text in (r["expr"], *r["annotations"].values()):
            for name in metric_names(text):
                used.setdefault(name, set()).add(r["alert"])
    return used


def test_dashboard_and_alerts_use_only_contract_metrics() -> None:
    used = _used_metrics()
    assert set(used) - CONTRACT == set(), {n: used[n] for n in set(used) - CONTRACT}
    # the names the operators' panels and alerts are built on
    assert {"shapeminer_prompt_last_run", "shapeminer_prompt_acceptance_ratio_baseline",
            "shapeminer_prompt_scheduled", "shapeminer_stage_duration_seconds",
            "shapeminer_reconstruction_seconds", "shapeminer_http_request_duration_seconds"} <= set(used)  # fmt: skip


def _file_runs(database_url: str) -> None:
    """A few runs in an empty catalogue: four succeeded runs of chair (a baseline for the latest), a failed lamp
    run, a crashed vase run, a succeeded folder run and a running URL-list run, with images and shapes."""
    from miner_core.catalogue.db import open_catalogue
    from miner_core.catalogue.filing import ensure_run
    from miner_core.catalogue.models import Cluster, Image, Run, Shape

    factory = open_catalogue(database_url)
    now = datetime.now(UTC)
    runs = [(f"chair-2026-12-0{d}", "prompt", "chair", "succeeded", 6 - d) for d in range(1, 5)]
    runs += [("lamp-2026-12-05", "prompt", "lamp", "failed", 1), ("vase-2026-12-05", "prompt", "vase", "crashed", 1),
             ("folder-run", "folder", None, "succeeded", 2), ("urls-run", "urls", None, "running", 0)]  # fmt: skip
    for k, (name, kind, prompt, status, days_ago) in enumerate(runs):
        run_id = ensure_run(factory, name, kind, prompt=prompt, source=None if prompt else f"/data/{name}",
                            settings={"device": "cpu"})  # fmt: skip
        started = now - timedelta(days=days_ago, hours=1)
        with factory() as s, s.begin():
            run = s.get(Run, run_id)
            assert run is not None
            run.status, run.started_at = status, started
            run.ended_at = None if status == "running" else started + timedelta(minutes=40)
            run.heartbeat_at = now
            run.stage = "file" if status == "succeeded" else "reconstruct"
            t = started.isoformat()
            run.stages = {
                stage: {"done": 4, "total": 4, "unit": "images", "started_at": t, "ended_at": t, "seconds": 5.0 + i}
                for i, stage in enumerate(("acquire", "masks", "group", "reconstruct", "file"))
            }
            run.stages["reconstruct"]["clusters"] = {"0": {"seconds": 3.5, "device": "cpu", "ok": True}}
            run.counts = {"acquisition": {"wikimedia": {"ok": 3}, "openverse": {"ok": 1}}} if prompt else {}
            for i, im_status in enumerate(("ok", "ok", "ok", "skipped", "failed")):
                source = "wikimedia" if i % 2 else "openverse"
                s.add(Image(run_id=run_id, source=f"https://example.org/{source}/{name}/{i}.jpg",
                            sha256=f"{k:02d}{i:062d}", status=im_status))  # fmt: skip
            if status == "succeeded":
                for label in range(3):
                    cl = Cluster(run_id=run_id, label=label, threshold=0.5, size=3)
                    s.add(cl)
                    s.flush()
                    s.add(Shape(cluster_id=cl.id, reprojection_loss=0.05 * (label + 1), one_minus_iou=0.1,
                                accepted=label < (1 if name.endswith("4") else 2), field_backend="grid",
                                timings={"init": 0.5, "optimise": 3.0, "mesh_and_score": 0.2}))  # fmt: skip


def test_dashboard_and_alerts_metrics_are_exposed_by_the_service(tmp_path: Path) -> None:
    """The service's real exposition, over a catalogue holding a few runs, has every metric the dashboard and
    the alerts use (per-prompt metrics only appear once prompts have runs)."""
    from fastapi.testclient import TestClient
    from prometheus_client.parser import text_string_to_metric_families

    from miner_core.service.app import create_app
    from miner_core.settings import Settings

    database_url = f"sqlite:///{tmp_path}/catalogue.db"
    _file_runs(database_url)
    kw: dict[str, Any] = {"database_url": database_url, "store_url": f"file://{tmp_path}/store",
                          "data_dir": tmp_path / "data", "run_launcher": "subprocess",
                          "prompt_source": "captions"}  # fmt: skip
    kw["scheduled_prompts"] = "chair,godzilla"  # SHAPEMINER_SCHEDULED_PROMPTS: chair, and one never run
    with TestClient(create_app(Settings(**kw))) as client:
        client.get("/healthz")  # one request timed into the latency histogram
        r = client.get("/metrics")
    assert r.status_code == 200, r.text
    families = {f.name: f for f in text_string_to_metric_families(r.text)}
    assert families["shapeminer_catalogue_up"].samples[0].value == 1
    used = _used_metrics()
    missing = set(used) - set(families)
    assert not missing, "not in GET /metrics: " + ", ".join(f"{n} (used by {sorted(used[n])})" for n in sorted(missing))
    for name in set(used) & HISTOGRAMS:
        assert families[name].type == "histogram", (name, families[name].type)


# ------------------------------------------------------------------------------------------------ compose


def test_compose_runs_prometheus_and_grafana_closed_by_default() -> None:
    compose = _compose()
    services = compose["services"]
    prom, graf = services["prometheus"], services["grafana"]
    for name, svc, repo, port in (("prometheus", prom, "prom/prometheus", 9090),
                                  ("grafana", graf, "grafana/grafana", 3000)):  # fmt: skip
        image, _, tag = svc["image"].partition(":")
        assert image == repo and re.fullmatch(r"v?\d+\.\d+\.\d+", tag), (name, svc["image"])  # pinned, no latest
        assert svc["ports"] == [f"{PUBLISH}:{port}:{port}"], (name, svc["ports"])
        # every bind mount is read-only and exists in the repository; the data lives in a named volume
        named = []
        for mount in svc["volumes"]:
            src, _, *mode = mount.split(":")
            if src.startswith((".", "/")):
                assert mode == ["ro"], (name, mount)
                assert (COMPOSE.parent / src).resolve().is_dir(), (name, mount)
                assert (COMPOSE.parent / src).resolve().is_relative_to(ROOT), (name, mount)
            else:
                named.append(src)
        assert named == [name] and name in compose["volumes"], (name, named)
    assert prom["image"] == "prom/prometheus:v2.55.1" and graf["image"] == "grafana/grafana:11.3.1"
    # Prometheus: its configuration where prometheus.yml's relative rule_files finds the alerts, 30 days kept
    assert "../deploy/prometheus:/etc/prometheus:ro" in prom["volumes"]
    assert "--config.file=/etc/prometheus/prometheus.yml" in prom["command"]
    assert "--storage.tsdb.retention.time=30d" in prom["command"]
    assert "prometheus:/prometheus" in prom["volumes"] and "--storage.tsdb.path=/prometheus" in prom["command"]
    assert prom["depends_on"]["api"] == {"condition": "service_healthy"}
    # Grafana: a required admin password, no anonymous access, no sign-up
    env = graf["environment"]
    assert re.fullmatch(r"\$\{GRAFANA_ADMIN_PASSWORD:\?[^}]+\}", env["GF_SECURITY_ADMIN_PASSWORD"])
    assert env["GF_AUTH_ANONYMOUS_ENABLED"] == "false" and env["GF_USERS_ALLOW_SIGN_UP"] == "false"
    assert "grafana:/var/lib/grafana" in graf["volumes"]
    # documented for the operators
    readme = (ROOT / "docker" / "README.md").read_text()
    assert "9090" in readme and "3000" in readme and "GRAFANA_ADMIN_PASSWORD" in readme
    assert all(r["alert"] in readme for r in _rules())


def test_scheduled_prompts_of_the_env_example_are_the_prefect_schedules() -> None:
    """SHAPEMINER_SCHEDULED_PROMPTS (what the missed-run warning and alert watch) lists exactly the prompts
    that deploy/prefect.yaml schedules."""
    from miner_core.settings import Settings
    from tests.test_deploy import _env_example

    deployments = yaml.safe_load((ROOT / "deploy" / "prefect.yaml").read_text())["deployments"]
    scheduled = {d["parameters"]["prompt"] for d in deployments if d.get("schedules") and "prompt" in d["parameters"]}
    listed = Settings(scheduled_prompts=_env_example()["SHAPEMINER_SCHEDULED_PROMPTS"]).scheduled_prompt_list()
    assert scheduled == set(listed) and len(listed) == len(scheduled) == 2
