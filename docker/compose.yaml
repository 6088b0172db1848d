# The whole service on one host: `docker compose -f docker/compose.yaml up`.
# Prefect server on its own PostgreSQL database (separate from the catalogue's), the catalogue on
# PostgreSQL, MinIO as the S3-compatible store, a CPU worker and the catalogue service (API, gallery and
# ops page on :8000). Change every CHANGE_ME.
services:
  db:
    image: postgres:16
    environment:
      POSTGRES_USER: shapeminer
      POSTGRES_PASSWORD: CHANGE_ME
      POSTGRES_DB: shapeminer
    volumes: [catalogue:/var/lib/postgresql/data]

  prefect-db:
    image: postgres:16
    environment:
      POSTGRES_USER: prefect
      POSTGRES_PASSWORD: CHANGE_ME
      POSTGRES_DB: prefect
    volumes: [prefect:/var/lib/postgresql/data]

  prefect:
    image: prefecthq/prefect:3.9.4-python3.11
    command: prefect server start --host 0.0.0.0
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://prefect:CHANGE_ME@prefect-db:5432/prefect
    ports: ["4200:4200"]
    depends_on: [prefect-db]

  minio:
    image: minio/minio:latest
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: shapeminer
      MINIO_ROOT_PASSWORD: CHANGE_ME
    ports: ["9000:9000", "9001:9001"]
    volumes: [objects:/data]

  migrate:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    command: ["db", "upgrade"]
    env_file: ../deploy/shapeminer.env.example
    depends_on: [db]

  worker-cpu:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    entrypoint: ["prefect", "worker", "start", "--pool", "cpu"]
    env_file: ../deploy/shapeminer.env.example
    environment:
      PREFECT_API_URL: http://prefect:4200/api
    depends_on: [prefect, db, minio, migrate]

  api:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    command: ["serve", "--host", "0.0.0.0", "--port", "8000"]
    env_file: ../deploy/shapeminer.env.example
    environment:
      PREFECT_API_URL: http://prefect:4200/api
    ports: ["8000:8000"]
    depends_on: [db, minio, migrate]

volumes:
  catalogue: {}
  prefect: {}
  objects: {}
