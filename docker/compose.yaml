# An MLflow server (PostgreSQL backend, proxied artifacts), a Ray head and a GPU Ray worker.
#   docker compose -f docker/compose.yaml up -d
#   docker compose -f docker/compose.yaml exec ray-head \
#     sdo-run experiments/formal.yaml --executor ray --ray-address auto --tracking-uri http://mlflow:5000
# Workers on one host share the run store through the `runs` volume (the store is the source of
# truth; only the driver writes MLflow). Not built or pulled on the project's own machines.
name: sdo

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_PASSWORD: mlflow
      POSTGRES_DB: mlflow
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      retries: 20

  mlflow:
    image: ghcr.io/mlflow/mlflow:v3.18.0
    depends_on:
      postgres: {condition: service_healthy}
    command: >
      bash -c "pip install --no-cache-dir psycopg2-binary==2.9.10 &&
               mlflow server --host 0.0.0.0 --port 5000
               --backend-store-uri postgresql://mlflow:mlflow@postgres:5432/mlflow
               --artifacts-destination /mlartifacts --serve-artifacts
               --allowed-hosts 'mlflow:5000,localhost:5000,127.0.0.1:5000'"
    # loopback only: the server has no authentication. To reach it from other hosts, put an
    # authenticating reverse proxy in front (or MLflow's `--app-name basic-auth`) before changing this.
    ports: ["127.0.0.1:5000:5000"]
    volumes: [mlartifacts:/mlartifacts]

  ray-head:
    build: {context: .., dockerfile: docker/Dockerfile.cpu}
    entrypoint: ["ray", "start", "--head", "--port=6379", "--num-gpus=0", "--block"]
    environment:
      MLFLOW_TRACKING_URI: http://mlflow:5000
    shm_size: 2gb
    volumes: [runs:/sdo/runs, cache:/cache]
    depends_on: [mlflow]

  ray-worker:
    build: {context: .., dockerfile: docker/Dockerfile.cuda}
    entrypoint: ["ray", "start", "--address=ray-head:6379", "--block"]
    shm_size: 8gb
    volumes: [runs:/sdo/runs, cache:/cache]
    depends_on: [ray-head]
    deploy:
      resources:
        reservations:
          devices: [{driver: nvidia, count: all, capabilities: [gpu]}]

volumes:
  pgdata: {}
  mlartifacts: {}
  runs: {}
  cache: {}
