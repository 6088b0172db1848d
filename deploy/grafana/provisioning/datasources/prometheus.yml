# Grafana's data source: the compose stack's Prometheus (docker/compose.yaml mounts this folder read-only
# at /etc/grafana/provisioning). The dashboard (deploy/grafana/dashboards/shapeminer.json) refers to it by
# its uid, `prometheus`; its alert list reads the alert rules of deploy/prometheus/alerts.yml through it.
apiVersion: 1

datasources:
  - name: Prometheus
    uid: prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      prometheusType: Prometheus
      prometheusVersion: 2.55.1
      timeInterval: 15s  # the scrape interval (deploy/prometheus/prometheus.yml)
      httpMethod: POST
      manageAlerts: true  # show the rules Prometheus evaluates (read-only) in Grafana's alerting pages
