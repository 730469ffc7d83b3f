# mcrl on one machine with object storage: an S3-compatible server (moto), a bucket, a small
# synthetic fleet, an ingest job into s3://mcrl/store and the API serving from it.
#
#   docker compose -f docker/docker-compose.yml up --build
#   curl -s localhost:8080/healthz
#
# The credentials below are moto's dummies; with real S3 drop AWS_ENDPOINT_URL/AWS_ALLOW_HTTP
# and pass real credentials (or an instance role).

x-aws-env: &aws-env
  AWS_ACCESS_KEY_ID: test
  AWS_SECRET_ACCESS_KEY: test
  AWS_REGION: us-east-1
  AWS_ENDPOINT_URL: http://s3:5000
  AWS_ALLOW_HTTP: "true"

services:
  s3:
    image: motoserver/moto:5.2.7
    command: ["-H", "0.0.0.0", "-p", "5000"]
    ports:
      - "127.0.0.1:5000:5000"
    healthcheck:
      test: ["CMD", "python3", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:5000/moto-api/')"]
      interval: 5s
      timeout: 3s
      retries: 20

  create-bucket:
    image: mcrl:cpu
    build:
      context: ..
      dockerfile: docker/Dockerfile
    entrypoint: ["curl", "-fsS", "-X", "PUT", "http://s3:5000/mcrl"]
    depends_on:
      s3:
        condition: service_healthy

  synth:
    image: mcrl:cpu
    command: ["synth", "--out", "/logs", "--logs", "4", "--seconds", "60", "--seed", "1"]
    volumes:
      - logs:/logs

  ingest:
    image: mcrl:cpu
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
    command: ["serve", "--store", "s3://mcrl/store", "--addr", "0.0.0.0:8080", "--pull-s", "30"]
    environment: *aws-env
    ports:
      - "127.0.0.1:8080:8080"
    healthcheck:
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8080/healthz"]
      interval: 15s
      timeout: 3s
      retries: 3
      start_period: 30s
    depends_on:
      ingest:
        condition: service_completed_successfully

volumes:
  logs:
