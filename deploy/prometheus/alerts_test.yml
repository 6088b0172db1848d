# promtool unit tests of alerts.yml: `promtool test rules deploy/prometheus/alerts_test.yml` (run by
# tests/test_monitoring.py). Each alert fires on a synthetic series and stays quiet on healthy ones; the
# series carry the labels the scrape adds (job, instance). Time starts at 0 (the Unix epoch): a start
# timestamp of 0 is a run that started when the test began.
rule_files:
  - alerts.yml

evaluation_interval: 30s

tests:
  # ---------------------------------------------------------------- failed and crashed latest runs
  - name: latest run failed or crashed
    interval: 1m
    input_series:
      # chair: its latest run failed, and stays so
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="chair",status="failed"}'
        values: '1x15'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="chair",status="succeeded"}'
        values: '0x15'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="chair",status="crashed"}'
        values: '0x15'
      # lamp: healthy, its latest run succeeded
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="lamp",status="failed"}'
        values: '0x15'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="lamp",status="succeeded"}'
        values: '1x15'
      # table: failed, then a new run started at 4m (running) and succeeded at 6m
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="table",status="failed"}'
        values: '1 1 1 1 0x11'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="table",status="running"}'
        values: '0 0 0 0 1 1 0x9'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="table",status="succeeded"}'
        values: '0 0 0 0 0 0 1x9'
      # the folder runs: the latest one crashed
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="(folder)",status="crashed"}'
        values: '1x15'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="(folder)",status="failed"}'
        values: '0x15'
    alert_rule_test:
      # pending for the first minute: nothing fires yet
      - eval_time: 30s
        alertname: ShapeMinerRunFailed
        exp_alerts: []
      - eval_time: 30s
        alertname: ShapeMinerRunCrashed
        exp_alerts: []
      - eval_time: 3m
        alertname: ShapeMinerRunFailed
        exp_alerts:
          - exp_labels: {severity: warning, job: shapeminer, instance: "api:8000", prompt: chair, status: failed}
            exp_annotations:
              summary: "Latest run of prompt chair failed"
              description: >-
                The latest mining run of prompt chair failed (a stage raised). The stage and the reason are on
                the service's ops page and in GET /api/runs; the alert clears when a later run of chair starts.
          - exp_labels: {severity: warning, job: shapeminer, instance: "api:8000", prompt: table, status: failed}
            exp_annotations:
              summary: "Latest run of prompt table failed"
              description: >-
                The latest mining run of prompt table failed (a stage raised). The stage and the reason are on
                the service's ops page and in GET /api/runs; the alert clears when a later run of table starts.
      # table's next run cleared it; chair still failed; lamp never fires
      - eval_time: 10m
        alertname: ShapeMinerRunFailed
        exp_alerts:
          - exp_labels: {severity: warning, job: shapeminer, instance: "api:8000", prompt: chair, status: failed}
            exp_annotations:
              summary: "Latest run of prompt chair failed"
              description: >-
                The latest mining run of prompt chair failed (a stage raised). The stage and the reason are on
                the service's ops page and in GET /api/runs; the alert clears when a later run of chair starts.
      - eval_time: 10m
        alertname: ShapeMinerRunCrashed
        exp_alerts:
          - exp_labels: {severity: warning, job: shapeminer, instance: "api:8000", prompt: "(folder)", status: crashed}
            exp_annotations:
              summary: "Latest run of prompt (folder) crashed"
              description: >-
                The latest mining run of prompt (folder) crashed: its flow process stopped beating (killed,
                out of memory, worker lost). Check the worker's logs and the Prefect flow run; the alert clears
                when a later run of (folder) starts.

  - name: every latest run succeeded
    interval: 1m
    input_series:
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="chair",status="succeeded"}'
        values: '1x15'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="chair",status="failed"}'
        values: '0x15'
      - series: 'shapeminer_prompt_last_run{job="shapeminer",instance="api:8000",prompt="chair",status="crashed"}'
        values: '0x15'
    alert_rule_test:
      - eval_time: 10m
        alertname: ShapeMinerRunFailed
        exp_alerts: []
      - eval_time: 10m
        alertname: ShapeMinerRunCrashed
        exp_alerts: []

  # ------------------------------------------------------------------------ scheduled prompts
  - name: scheduled prompts that missed their day or never ran
    interval: 1m
    input_series:
      # chair: scheduled, its latest run started at 0 and none since
      - series: 'shapeminer_prompt_scheduled{job="shapeminer",instance="api:8000",prompt="chair"}'
        values: '1x1700'
      - series: 'shapeminer_prompt_last_run_start_timestamp_seconds{job="shapeminer",instance="api:8000",prompt="chair"}'
        values: '0x1700'
      # godzilla: scheduled and healthy, a run at 0 and the next at 24 h
      - series: 'shapeminer_prompt_scheduled{job="shapeminer",instance="api:8000",prompt="godzilla"}'
        values: '1x1700'
      - series: 'shapeminer_prompt_last_run_start_timestamp_seconds{job="shapeminer",instance="api:8000",prompt="godzilla"}'
        values: '0x1439 86400x260'
      # lamp: ran once at 0, but no schedule mines it: never alerts
      - series: 'shapeminer_prompt_last_run_start_timestamp_seconds{job="shapeminer",instance="api:8000",prompt="lamp"}'
        values: '0x1700'
      # vase: scheduled, never ran
      - series: 'shapeminer_prompt_scheduled{job="shapeminer",instance="api:8000",prompt="vase"}'
        values: '1x1700'
      # mug: scheduled, first ran at 10 h
      - series: 'shapeminer_prompt_scheduled{job="shapeminer",instance="api:8000",prompt="mug"}'
        values: '1x1700'
      - series: 'shapeminer_prompt_last_run_start_timestamp_seconds{job="shapeminer",instance="api:8000",prompt="mug"}'
        values: '_x599 36000x1100'
    alert_rule_test:
      - eval_time: 25h
        alertname: ShapeMinerScheduledPromptMissed
        exp_alerts: []
      - eval_time: 25h
        alertname: ShapeMinerScheduledPromptNeverRan
        exp_alerts: []
      # 26 h + 5 m: chair is overdue but still pending (for: 10m)
      - eval_time: 26h5m
        alertname: ShapeMinerScheduledPromptMissed
        exp_alerts: []
      - eval_time: 27h
        alertname: ShapeMinerScheduledPromptMissed
        exp_alerts:
          - exp_labels: {severity: warning, job: shapeminer, instance: "api:8000", prompt: chair}
            exp_annotations:
              summary: "Scheduled prompt chair has not run for 1d 3h 0m 0s"
              description: >-
                The latest run of the scheduled prompt chair started 1d 3h 0m 0s ago (more than 26 h): its
                schedule did not start a run. Check the Prefect deployment's schedule, the work pool and its
                workers.
      - eval_time: 27h
        alertname: ShapeMinerScheduledPromptNeverRan
        exp_alerts:
          - exp_labels: {severity: warning, job: shapeminer, instance: "api:8000", prompt: vase}
            exp_annotations:
              summary: "Scheduled prompt vase has never run"
              description: >-
                The prompt vase is scheduled (SHAPEMINER_SCHEDULED_PROMPTS) but has no run in the catalogue
                after 26 h. Check that a Prefect deployment mines it on a schedule and that its work pool has a
                worker.

  - name: scheduled prompts that run daily
    interval: 1m
    input_series:
      - series: 'shapeminer_prompt_scheduled{job="shapeminer",instance="api:8000",prompt="chair"}'
        values: '1x1700'
      - series: 'shapeminer_prompt_last_run_start_timestamp_seconds{job="shapeminer",instance="api:8000",prompt="chair"}'
        values: '0x1439 86400x260'
    alert_rule_test:
      - eval_time: 28h
        alertname: ShapeMinerScheduledPromptMissed
        exp_alerts: []
      - eval_time: 28h
        alertname: ShapeMinerScheduledPromptNeverRan
        exp_alerts: []

  # ------------------------------------------------------------------------------ acceptance
  - name: acceptance against the baseline
    interval: 1m
    input_series:
      # chair: 20 % accepted against a baseline of 60 %
      - series: 'shapeminer_prompt_acceptance_ratio{job="shapeminer",instance="api:8000",prompt="chair"}'
        values: '0.2x15'
      - series: 'shapeminer_prompt_acceptance_ratio_baseline{job="shapeminer",instance="api:8000",prompt="chair"}'
        values: '0.6x15'
      # lamp: 40 % against 60 %, lower but not under half
      - series: 'shapeminer_prompt_acceptance_ratio{job="shapeminer",instance="api:8000",prompt="lamp"}'
        values: '0.4x15'
      - series: 'shapeminer_prompt_acceptance_ratio_baseline{job="shapeminer",instance="api:8000",prompt="lamp"}'
        values: '0.6x15'
      # vase: 10 %, but fewer than 3 previous runs (no baseline)
      - series: 'shapeminer_prompt_acceptance_ratio{job="shapeminer",instance="api:8000",prompt="vase"}'
        values: '0.1x15'
      # mug: a baseline, its latest run had no shapes (no ratio)
      - series: 'shapeminer_prompt_acceptance_ratio_baseline{job="shapeminer",instance="api:8000",prompt="mug"}'
        values: '0.5x15'
      # table: dropped to 10 % for 3 minutes (a run), then a better run (50 %) succeeded
      - series: 'shapeminer_prompt_acceptance_ratio{job="shapeminer",instance="api:8000",prompt="table"}'
        values: '0.1 0.1 0.1 0.5x12'
      - series: 'shapeminer_prompt_acceptance_ratio_baseline{job="shapeminer",instance="api:8000",prompt="table"}'
        values: '0.5x15'
    alert_rule_test:
      - eval_time: 2m
        alertname: ShapeMinerAcceptanceDrop
        exp_alerts: []
      - eval_time: 10m
        alertname: ShapeMinerAcceptanceDrop
        exp_alerts:
          - exp_labels: {severity: warning, job: shapeminer, instance: "api:8000", prompt: chair}
            exp_annotations:
              summary: "Acceptance of prompt chair dropped to 20%"
              description: >-
                The latest succeeded run of prompt chair accepted 20% of its shapes, under half of its
                baseline of 60% (the median of its previous succeeded runs). Look at the run's images
                (sources, masks) and the models it used.

  # ---------------------------------------------------------------- the service and its catalogue
  - name: catalogue and scrape target down
    interval: 1m
    input_series:
      - series: 'shapeminer_catalogue_up{job="shapeminer",instance="api:8000"}'
        values: '1 1 0x13'
      - series: 'up{job="shapeminer",instance="api:8000"}'
        values: '1 0x14'
      # another job's target down: not ours
      - series: 'up{job="node",instance="host:9100"}'
        values: '0x15'
    alert_rule_test:
      # down since 2m / 1m: pending for 5 minutes
      - eval_time: 4m
        alertname: ShapeMinerCatalogueDown
        exp_alerts: []
      - eval_time: 4m
        alertname: ShapeMinerTargetDown
        exp_alerts: []
      - eval_time: 8m
        alertname: ShapeMinerCatalogueDown
        exp_alerts:
          - exp_labels: {severity: critical, job: shapeminer, instance: "api:8000"}
            exp_annotations:
              summary: "The catalogue does not answer the service (api:8000)"
              description: >-
                The catalogue service on api:8000 cannot read the catalogue database: no prompt's runs,
                schedules or acceptance can be watched (every per-prompt metric is missing) until it answers
                again. Check the database (`db` in docker/compose.yaml) and SHAPEMINER_DATABASE_URL.
      - eval_time: 8m
        alertname: ShapeMinerTargetDown
        exp_alerts:
          - exp_labels: {severity: critical, job: shapeminer, instance: "api:8000"}
            exp_annotations:
              summary: "Prometheus cannot scrape the catalogue service (api:8000)"
              description: >-
                The scrape of api:8000/metrics has failed for 5 minutes: the catalogue service is down or
                unreachable, and no prompt's alerts can fire meanwhile. Check the `api` service.

  - name: catalogue and scrape target up, or only briefly away
    interval: 1m
    input_series:
      # the catalogue away for 3 minutes at a time: never 5 minutes in a row
      - series: 'shapeminer_catalogue_up{job="shapeminer",instance="api:8000"}'
        values: '1 0 0 0 1 0 0 0 1 0 0 0 1 1 1'
      - series: 'up{job="shapeminer",instance="api:8000"}'
        values: '1x15'
    alert_rule_test:
      - eval_time: 14m
        alertname: ShapeMinerCatalogueDown
        exp_alerts: []
      - eval_time: 14m
        alertname: ShapeMinerTargetDown
        exp_alerts: []
