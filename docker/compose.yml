# A local atlasmorph fleet in one command, from the repository root:
#   docker compose -f docker/compose.yml up --build
# PostgreSQL (job store), an S3-compatible store (moto's server, with the bucket made at start), one
# API process (serve --workers 0, on localhost:8080) and two worker processes, as on Kubernetes
# (deploy/helm). A throwaway fleet: PostgreSQL keeps its data on a tmpfs and moto its objects in
# memory, so the two always start empty together (a store that outlived the other would name blobs
# that are gone). The API's token is printed by the `token` service: docker compose -f
# docker/compose.yml logs token.

# What every atlasmorph process shares: the image, the stores, the job budget, and the same
# lock-down as the Kubernetes pods (non-root from the image, read-only root file system, no
# capabilities, no privilege escalation; /data is the image's volume, /tmp a tmpfs).
x-atlasmorph: &atlasmorph
  image: atlasmorph:local
  build:
    context: ..
    dockerfile: docker/Dockerfile
  read_only: true
  cap_drop: [ALL]
  security_opt: [no-new-privileges:true]
  tmpfs: [/tmp]
  environment:
    ATLASMORPH_DATABASE_URL: postgres://atlasmorph:atlasmorph@postgres:5432/atlasmorph
    ATLASMORPH_BLOB_URL: s3://atlasmorph/blobs
    # moto takes any keys; plain http needs AWS_ALLOW_HTTP.
    AWS_ENDPOINT_URL: http://s3:5000
    AWS_REGION: us-east-1
    AWS_ACCESS_KEY_ID: local
    AWS_SECRET_ACCESS_KEY: local
    AWS_ALLOW_HTTP: "true"
    # 3 GiB per job: a worker's memory limit below is 1 job × this + 1 GiB = 4 GiB. The API refuses
    # larger jobs against the same value (422 job_too_large).
    ATLASMORPH_MAX_JOB_MEMORY_BYTES: "3221225472"
    # 1 GiB of uploads decoding at once: the API's limit is this + 1 GiB = 2 GiB.
    ATLASMORPH_MAX_INGEST_MEMORY_BYTES: "1073741824"
    ATLASMORPH_DRAIN_SECONDS: "60"
    ATLASMORPH_METRICS_LISTEN: 0.0.0.0:9090
  depends_on: &stores
    postgres:
      condition: service_healthy
    s3-bucket:
      condition: service_completed_successfully

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: atlasmorph
      POSTGRES_PASSWORD: atlasmorph
      POSTGRES_DB: atlasmorph
    tmpfs: [/var/lib/postgresql/data]
    healthcheck:
      test: [CMD, pg_isready, -U, atlasmorph, -d, atlasmorph]
      interval: 2s
      timeout: 5s
      retries: 30

  s3:
    image: motoserver/moto:latest
    environment:
      MOTO_PORT: "5000"

  # Makes the bucket once moto answers (moto's image carries boto3), then exits 0.
  s3-bucket:
    image: motoserver/moto:latest
    depends_on: [s3]
    entrypoint:
      - python
      - -c
      - |
        import time, boto3
        s3 = boto3.client("s3", endpoint_url="http://s3:5000", region_name="us-east-1",
                          aws_access_key_id="local", aws_secret_access_key="local")
        for attempt in range(60):
            try:
                s3.create_bucket(Bucket="atlasmorph")
                print("bucket atlasmorph ready")
                break
            except Exception:
                if attempt == 59:
                    raise
                time.sleep(1)

  # The API listens on a non-loopback address, so it starts only once a token exists: this one
  # prints one (a new one at each `up`; the stores start empty anyway) and exits.
  token:
    <<: *atlasmorph
    command: [token, create, --tenant, local, --name, compose]

  api:
    <<: *atlasmorph
    command: [serve, --workers, "0"]
    ports: ["8080:8080"]
    mem_limit: 2g
    depends_on:
      <<: *stores
      token:
        condition: service_completed_successfully

  worker:
    <<: *atlasmorph
    command: [worker, --concurrency, "1"]
    deploy:
      replicas: 2
    # Memory: the cgroup limit is what job_memory_budget_bytes (0) takes, minus 1 GiB: one 3 GiB job.
    mem_limit: 4g
    # On SIGTERM a worker drains for up to ATLASMORPH_DRAIN_SECONDS (60); Compose's default of 10 s
    # before SIGKILL would cut that short.
    stop_grace_period: 90s
