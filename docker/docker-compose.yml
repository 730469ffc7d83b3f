# mcrl on one machine with object storage: an S3-compatible server (moto), a bucket, a small
# synthetic fleet, an ingest job into s3://mcrl/store and the API serving from it. Every
# service shares the host's network and listens on 127.0.0.1 only; the ports are variables so
# that a test can pick free ones (`tests/e2e/containers.rs`,
# `compose_serves_from_the_bucket_that_its_ingest_job_filled`, runs exactly this file).
#
#   make images        # mcrl:cpu and mcrl-moto:5.2.7, built without a registry
#   docker compose -f docker/docker-compose.yml up -d     # or docker-compose (Debian's)
#   curl -s 127.0.0.1:8080/healthz
#
# The credentials below are moto's dummies; with real S3 drop AWS_ENDPOINT_URL/AWS_ALLOW_HTTP
# and pass real credentials (or an instance role).

x-aws-env: &aws-env
  AWS_ACCESS_KEY_ID: test
  AWS_SECRET_ACCESS_KEY: test
  AWS_REGION: us-east-1
  AWS_ENDPOINT_URL: http://127.0.0.1:${MCRL_S3_PORT:-5000}
  AWS_ALLOW_HTTP: "true"

services:
  s3:
    image: mcrl-moto:5.2.7
    network_mode: host
    command: ["-H", "127.0.0.1", "-p", "${MCRL_S3_PORT:-5000}"]
    healthcheck:
      test: ["CMD", "/opt/moto/bin/python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:${MCRL_S3_PORT:-5000}/moto-api/')"]
      interval: 2s
      timeout: 3s
      retries: 30

  create-bucket:
    image: mcrl:cpu
    network_mode: host
    entrypoint: ["curl", "-fsS", "-X", "PUT", "http://127.0.0.1:${MCRL_S3_PORT:-5000}/mcrl"]
    depends_on:
      s3:
        condition: service_healthy

  synth:
    image: mcrl:cpu
    network_mode: host
    command: ["synth", "--out", "/logs", "--logs", "2", "--seconds", "20", "--seed", "1", "--width", "256", "--height", "136"]
    volumes:
      - logs:/logs

  ingest:
    image: mcrl:cpu
    network_mode: host
    command: ["ingest", "/logs", "--store", "s3://mcrl/store", "--json"]
    environment: *aws-env
    volumes:
      - logs:/logs:ro
    depends_on:
      create-bucket:
        condition: service_completed_successfully
      synth:
        condition: service_completed_successfully

  api:
    image: mcrl:cpu
    network_mode: host
    command: ["serve", "--store", "s3://mcrl/store", "--addr", "127.0.0.1:${MCRL_API_PORT:-8080}", "--pull-s", "30"]
    environment: *aws-env
    healthcheck:
      test: ["CMD", "curl", "-fsS", "-o", "/dev/null", "http://127.0.0.1:${MCRL_API_PORT:-8080}/healthz"]
      interval: 5s
      timeout: 3s
      retries: 3
      start_period: 30s
    depends_on:
      ingest:
        condition: service_completed_successfully

volumes:
  logs:
