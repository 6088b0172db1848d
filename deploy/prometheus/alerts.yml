# Alerts on the catalogue service's metrics (docker/README.md, "Prometheus and Grafana"). Every alert has a
# `severity` label (warning: a run or a prompt needs a look; critical: the service or its catalogue is
# away, so nothing else can be trusted) and names the prompt in its summary and description. Unit tests of
# each rule, firing and quiet: alerts_test.yml (`promtool test rules deploy/prometheus/alerts_test.yml`).
groups:
  - name: shapeminer
    rules:
      # shapeminer_prompt_last_run is one-hot over the statuses of each prompt's latest run: these fire
      # while the latest run of a prompt is failed / crashed, and clear when a later run of it starts.
      - alert: ShapeMinerRunFailed
        expr: shapeminer_prompt_last_run{status="failed"} == 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Latest run of prompt {{ $labels.prompt }} failed"
          description: >-
            The latest mining run of prompt {{ $labels.prompt }} failed (a stage raised). The stage and the
            reason are on the service's ops page and in GET /api/runs; the alert clears when a later run of
            {{ $labels.prompt }} starts.

      - alert: ShapeMinerRunCrashed
        expr: shapeminer_prompt_last_run{status="crashed"} == 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Latest run of prompt {{ $labels.prompt }} crashed"
          description: >-
            The latest mining run of prompt {{ $labels.prompt }} crashed: its flow process stopped
            beating (killed, out of memory, worker lost). Check the worker's logs and the Prefect flow
            run; the alert clears when a later run of {{ $labels.prompt }} starts.

      # a scheduled prompt (SHAPEMINER_SCHEDULED_PROMPTS) is mined daily: its latest run started more than
      # 26 hours ago (the schedule's day plus two hours of slack) ...
      - alert: ShapeMinerScheduledPromptMissed
        expr: >-
          (time() - shapeminer_prompt_last_run_start_timestamp_seconds) > 26 * 3600
          and on(prompt) shapeminer_prompt_scheduled == 1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "Scheduled prompt {{ $labels.prompt }} has not run for {{ $value | humanizeDuration }}"
          description: >-
            The latest run of the scheduled prompt {{ $labels.prompt }} started
            {{ $value | humanizeDuration }} ago (more than 26 h): its schedule did not start a run. Check the
            Prefect deployment's schedule, the work pool and its workers.

      # ... or it never ran at all, 26 hours after it was scheduled
      - alert: ShapeMinerScheduledPromptNeverRan
        expr: >-
          shapeminer_prompt_scheduled == 1
          unless on(prompt) shapeminer_prompt_last_run_start_timestamp_seconds
        for: 26h
        labels:
          severity: warning
        annotations:
          summary: "Scheduled prompt {{ $labels.prompt }} has never run"
          description: >-
            The prompt {{ $labels.prompt }} is scheduled (SHAPEMINER_SCHEDULED_PROMPTS) but has no run in
            the catalogue after 26 h. Check that a Prefect deployment mines it on a schedule and that its
            work pool has a worker.

      # the latest succeeded run of a prompt accepted under half the shapes its previous runs did (the
      # baseline is absent with fewer than 3 previous succeeded runs: no alert then). Matched on the prompt
      # and the target (a bare on(prompt) would drop job and instance from the alert's labels)
      - alert: ShapeMinerAcceptanceDrop
        expr: >-
          shapeminer_prompt_acceptance_ratio
          < on(job, instance, prompt) (0.5 * shapeminer_prompt_acceptance_ratio_baseline)
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "Acceptance of prompt {{ $labels.prompt }} dropped to {{ $value | humanizePercentage }}"
          description: >-
            The latest succeeded run of prompt {{ $labels.prompt }} accepted {{ $value | humanizePercentage }}
            of its shapes, under half of its baseline{{ with printf "shapeminer_prompt_acceptance_ratio_baseline{prompt=%q}" $labels.prompt | query }}
            of {{ . | first | value | humanizePercentage }}{{ end }} (the median of its previous succeeded
            runs). Look at the run's images (sources, masks) and the models it used.

      - alert: ShapeMinerCatalogueDown
        expr: shapeminer_catalogue_up == 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "The catalogue does not answer the service ({{ $labels.instance }})"
          description: >-
            The catalogue service on {{ $labels.instance }} cannot read the catalogue database: no prompt's
            runs, schedules or acceptance can be watched (every per-prompt metric is missing) until it
            answers again. Check the database (`db` in docker/compose.yaml) and SHAPEMINER_DATABASE_URL.

      - alert: ShapeMinerTargetDown
        expr: up{job="shapeminer"} == 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "Prometheus cannot scrape the catalogue service ({{ $labels.instance }})"
          description: >-
            The scrape of {{ $labels.instance }}/metrics has failed for 5 minutes: the catalogue service is
            down or unreachable, and no prompt's alerts can fire meanwhile. Check the `api` service.
