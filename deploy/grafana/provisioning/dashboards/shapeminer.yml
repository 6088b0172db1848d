# Grafana loads the dashboards of deploy/grafana/dashboards (mounted read-only at
# /var/lib/grafana/dashboards by docker/compose.yaml) into the folder "Shape Miner". Edits made in the UI
# are not saved back: change the JSON file in the repository instead.
apiVersion: 1

providers:
  - name: shapeminer
    orgId: 1
    folder: Shape Miner
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 60
    options:
      path: /var/lib/grafana/dashboards
      foldersFromFilesStructure: false
