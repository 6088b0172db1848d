# The whole service on one host: `docker compose -f docker/compose.yaml up` (see docker/README.md first).
# Prefect server on its own PostgreSQL database (separate from the catalogue's), the catalogue on
# PostgreSQL, MinIO as the S3-compatible store, a CPU worker and the catalogue service (API, gallery and
# ops page on :8000), Prometheus (:9090) scraping the service's /metrics and evaluating the alerts of
# deploy/prometheus, and Grafana (:3000) with the data source and the dashboard of deploy/grafana.
#
# Closed by default:
# - every published port binds 127.0.0.1 unless the operator opts in with SHAPEMINER_PUBLISH_ADDR (the
#   MinIO console stays on loopback whatever it is set to);
# - every secret comes from the environment or docker/.env (`${VAR:?}`: compose refuses to start without
#   it); nothing here or in deploy/shapeminer.env.example is a usable default;
# - the Prefect API needs basic auth (PREFECT_AUTH_STRING, "user:password");
# - the service and the worker use scoped MinIO keys (read-only / read-write on the one bucket) that
#   minio-init creates; MinIO's root credentials stay in minio and minio-init.
# Passwords end up in URLs (database connection strings): use URL-safe values (`openssl rand -hex 32`).

x-catalogue-db-url: &catalogue_db_url
  SHAPEMINER_DATABASE_URL: "postgresql+psycopg://shapeminer:${CATALOGUE_DB_PASSWORD:?set CATALOGUE_DB_PASSWORD (docker/README.md)}@db:5432/shapeminer"

x-prefect-client: &prefect_client
  PREFECT_API_URL: http://prefect:4200/api
  PREFECT_API_AUTH_STRING: "${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING to user:password (docker/README.md)}"

services:
  db:
    image: postgres:16.10
    environment:
      POSTGRES_USER: shapeminer
      POSTGRES_PASSWORD: "${CATALOGUE_DB_PASSWORD:?set CATALOGUE_DB_PASSWORD (docker/README.md)}"
      POSTGRES_DB: shapeminer
    volumes: [catalogue:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "shapeminer", "-d", "shapeminer"]
      interval: 5s
      timeout: 5s
      retries: 20

  prefect-db:
    image: postgres:16.10
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: "${PREFECT_DB_PASSWORD:?set PREFECT_DB_PASSWORD (docker/README.md)}"
      POSTGRES_DB: prefect
    volumes: [prefect:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "prefect", "-d", "prefect"]
      interval: 5s
      timeout: 5s
      retries: 20

  prefect:
    image: prefecthq/prefect:3.9.4-python3.11
    # all interfaces inside the compose network (the worker and the service reach it as prefect:4200);
    # published on loopback only (below)
    command: prefect server start --host 0.0.0.0
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: "postgresql+asyncpg://prefect:${PREFECT_DB_PASSWORD:?set PREFECT_DB_PASSWORD (docker/README.md)}@prefect-db:5432/prefect"
      # basic auth on the whole API (the UI asks for it); clients send PREFECT_API_AUTH_STRING
      PREFECT_SERVER_API_AUTH_STRING: "${PREFECT_AUTH_STRING:?set PREFECT_AUTH_STRING to user:password (docker/README.md)}"
    ports: ["${SHAPEMINER_PUBLISH_ADDR:-127.0.0.1}:4200:4200"]
    depends_on:
      prefect-db: {condition: service_healthy}
    healthcheck:
      test:
        - CMD
        - python
        - -c
        - >-
          import base64, os, urllib.request;
          auth = base64.b64encode(os.environ["PREFECT_SERVER_API_AUTH_STRING"].encode()).decode();
          urllib.request.urlopen(urllib.request.Request("http://127.0.0.1:4200/api/health",
          headers={"Authorization": "Basic " + auth}), timeout=5)
      interval: 10s
      timeout: 10s
      retries: 30

  minio:
    image: minio/minio:RELEASE.2025-09-07T16-13-09Z
    command: server /data --console-address :9001
    environment:
      # root credentials: only minio and minio-init ever see them
      MINIO_ROOT_USER: "${MINIO_ROOT_USER:-minio-admin}"
      MINIO_ROOT_PASSWORD: "${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (docker/README.md)}"
    ports:
      - "${SHAPEMINER_PUBLISH_ADDR:-127.0.0.1}:9000:9000"
      # the console: loopback only, whatever SHAPEMINER_PUBLISH_ADDR says (reach it through an SSH tunnel)
      - "127.0.0.1:9001:9001"
    volumes: [objects:/data]
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]  # the image has mc, but no curl or wget
      interval: 5s
      timeout: 5s
      retries: 20

  # one shot: the bucket, a read-only and a read-write policy on that bucket only, and a user for each
  # (the service reads with the first, the workers write with the second); safe to run again
  minio-init:
    image: minio/mc:RELEASE.2025-08-13T08-35-41Z
    entrypoint: ["/bin/sh", "/minio-init/init.sh"]
    environment:
      MINIO_ROOT_USER: "${MINIO_ROOT_USER:-minio-admin}"
      MINIO_ROOT_PASSWORD: "${MINIO_ROOT_PASSWORD:?set MINIO_ROOT_PASSWORD (docker/README.md)}"
      SHAPEMINER_BUCKET: shapeminer
      API_S3_ACCESS_KEY: shapeminer-api
      API_S3_SECRET_KEY: "${API_S3_SECRET_KEY:?set API_S3_SECRET_KEY (docker/README.md)}"
      WORKER_S3_ACCESS_KEY: shapeminer-worker
      WORKER_S3_SECRET_KEY: "${WORKER_S3_SECRET_KEY:?set WORKER_S3_SECRET_KEY (docker/README.md)}"
    volumes: ["./minio:/minio-init:ro"]
    depends_on:
      minio: {condition: service_healthy}

  migrate:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    command: ["db", "upgrade"]
    env_file: ../deploy/shapeminer.env.example  # the non-secret settings; secrets below override its blanks
    environment:
      <<: *catalogue_db_url
    depends_on:
      db: {condition: service_healthy}

  worker-cpu:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    entrypoint: ["prefect", "worker", "start", "--pool", "cpu"]
    env_file: ../deploy/shapeminer.env.example
    environment:
      <<: [*catalogue_db_url, *prefect_client]
      # the read-write key on the bucket (minio-init), never MinIO's root user
      SHAPEMINER_S3_ACCESS_KEY_ID: shapeminer-worker
      SHAPEMINER_S3_SECRET_ACCESS_KEY: "${WORKER_S3_SECRET_KEY:?set WORKER_S3_SECRET_KEY (docker/README.md)}"
    depends_on:
      db: {condition: service_healthy}
      prefect: {condition: service_healthy}
      minio-init: {condition: service_completed_successfully}
      migrate: {condition: service_completed_successfully}

  api:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    # all interfaces inside the container; published on loopback only (below)
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    env_file: ../deploy/shapeminer.env.example
    environment:
      <<: [*catalogue_db_url, *prefect_client]
      # runs go to the Prefect workers (which hold the write key), never to a subprocess of the service
      SHAPEMINER_RUN_LAUNCHER: prefect
      # the run pages link each run to its flow run in the Prefect UI, as the operator's browser reaches it
      SHAPEMINER_PREFECT_UI_URL: "http://${SHAPEMINER_PUBLISH_ADDR:-127.0.0.1}:4200"
      # the read-only key on the bucket (minio-init): the service only reads the store
      SHAPEMINER_S3_ACCESS_KEY_ID: shapeminer-api
      SHAPEMINER_S3_SECRET_ACCESS_KEY: "${API_S3_SECRET_KEY:?set API_S3_SECRET_KEY (docker/README.md)}"
      # the bearer token of the write endpoints (at least 16 characters; `shapeminer serve` refuses less)
      SHAPEMINER_API_TOKEN: "${SHAPEMINER_API_TOKEN:?set SHAPEMINER_API_TOKEN (docker/README.md)}"
    ports: ["${SHAPEMINER_PUBLISH_ADDR:-127.0.0.1}:8000:8000"]
    depends_on:
      db: {condition: service_healthy}
      prefect: {condition: service_healthy}
      minio-init: {condition: service_completed_successfully}
      migrate: {condition: service_completed_successfully}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=5)"]
      interval: 10s
      timeout: 10s
      retries: 10

  # scrapes api:8000/metrics every 15 s and evaluates deploy/prometheus/alerts.yml (docker/README.md); the
  # folder is mounted read-only where prometheus.yml finds its rule file (`rule_files: [alerts.yml]`)
  prometheus:
    image: prom/prometheus:v2.55.1
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=30d
      - --web.console.libraries=/usr/share/prometheus/console_libraries
      - --web.console.templates=/usr/share/prometheus/consoles
    # no auth of its own (its admin and lifecycle APIs stay off): published on loopback by default (below),
    # like every port; open SHAPEMINER_PUBLISH_ADDR only behind a firewall or a proxy with auth
    ports: ["${SHAPEMINER_PUBLISH_ADDR:-127.0.0.1}:9090:9090"]
    volumes:
      - ../deploy/prometheus:/etc/prometheus:ro
      - prometheus:/prometheus
    depends_on:
      api: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:9090/-/ready"]  # busybox wget, no curl
      interval: 10s
      timeout: 5s
      retries: 10

  # the Prometheus data source and the "Shape Miner operations" dashboard, provisioned read-only; sign-in
  # required (admin / GRAFANA_ADMIN_PASSWORD), no anonymous access, no sign-up
  grafana:
    image: grafana/grafana:11.3.1
    environment:
      # the admin's password when the volume is first created (later: `grafana cli admin reset-admin-password`)
      GF_SECURITY_ADMIN_PASSWORD: "${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD (docker/README.md)}"
      GF_AUTH_ANONYMOUS_ENABLED: "false"
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_ANALYTICS_CHECK_FOR_UPDATES: "false"
    ports: ["${SHAPEMINER_PUBLISH_ADDR:-127.0.0.1}:3000:3000"]
    volumes:
      - ../deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ../deploy/grafana/dashboards:/var/lib/grafana/dashboards:ro
      - grafana:/var/lib/grafana
    depends_on:
      prometheus: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:3000/api/health"]
      interval: 10s
      timeout: 5s
      retries: 10

volumes:
  catalogue: {}
  prefect: {}
  objects: {}
  prometheus: {}
  grafana: {}
