# Prometheus of the compose stack (docker/compose.yaml mounts this folder read-only at /etc/prometheus):
# scrapes the catalogue service's /metrics (gauges computed from the catalogue at each scrape) and evaluates
# the alerts of alerts.yml (unit-tested by alerts_test.yml: `promtool test rules alerts_test.yml`).
# Check it with `promtool check config deploy/prometheus/prometheus.yml` (tests/test_monitoring.py does).
global:
  scrape_interval: 15s
  evaluation_interval: 30s

# relative to this file: /etc/prometheus/alerts.yml in the container, deploy/prometheus/alerts.yml here
rule_files:
  - alerts.yml

scrape_configs:
  - job_name: shapeminer
    scrape_interval: 15s
    scrape_timeout: 10s
    metrics_path: /metrics
    static_configs:
      - targets: ["api:8000"]  # the compose service `api` (`shapeminer serve --port 8000`)
