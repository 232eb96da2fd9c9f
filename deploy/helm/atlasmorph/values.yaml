# Values of the atlasmorph chart. The pods run locked down whatever is set here: non-root (uid
# 10001, the image's user), read-only root file system, no privilege escalation, every capability
# dropped, no service-account token (templates/_helpers.tpl). Memory limits are computed from the
# service's budgets below, never set by hand, so a limit cannot fall under what the service may
# reserve (tests/deploy.rs renders the chart and checks the sums).

image:
  repository: atlasmorph
  # Empty: the chart's appVersion.
  tag: ""
  pullPolicy: IfNotPresent
imagePullSecrets: []

# Secrets are referenced, never created by the chart: make them with `kubectl create secret`,
# External Secrets, Sealed Secrets or the like, and name them here (deploy/README.md).
secrets:
  # Required. The job store: postgres://USER:PASSWORD@HOST:5432/DB (ATLASMORPH_DATABASE_URL).
  database:
    name: atlasmorph-database
    key: database-url
  # Static S3 keys (AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY). An empty name sets neither, for a
  # pod identity (IRSA, workload identity) or an instance role instead.
  s3:
    name: atlasmorph-s3
    accessKeyIdKey: access-key-id
    secretAccessKeyKey: secret-access-key
  # The HMAC key of the callbacks' X-Atlasmorph-Signature (ATLASMORPH_CALLBACK_SECRET). An empty
  # name leaves callbacks unsigned.
  callback:
    name: ""
    key: callback-secret

# Blobs (volumes, atlases, results). With an S3 URL every pod reads and writes the bucket and /data
# is only scratch space (an emptyDir). With an empty URL blobs stay in a folder, which every pod must
# then share: name a ReadWriteMany claim in `persistence.existingClaim`.
blobs:
  # ATLASMORPH_BLOB_URL: s3://BUCKET/PREFIX.
  url: s3://atlasmorph/blobs
  # AWS_ENDPOINT_URL of an S3-compatible store (MinIO, Ceph, …); empty: AWS itself.
  endpoint: ""
  # AWS_REGION.
  region: us-east-1
  # AWS_ALLOW_HTTP=true: needed for an endpoint on plain http (an in-cluster store without TLS).
  allowHttp: false
persistence:
  existingClaim: ""
# Scratch space under /data (zip entries spooled one at a time, decoded uploads, a job's work
# folder): ephemeral, per pod.
scratch:
  sizeLimit: 20Gi

# Service configuration keys (README, "Configuration"), each set in the pods as ATLASMORPH_<KEY>
# through one ConfigMap; lists are written comma-separated. The chart sets listen, metrics_listen
# (metrics.port), data_dir (/data) and blob_url itself, and the role of each pod by its arguments
# (`serve --workers 0`, `worker --concurrency N`).
config:
  # 3 GiB of uploads decoding at once: an API pod's memory limit is this + 1 GiB = 4 GiB.
  max_ingest_memory_bytes: 3221225472
  # 6 GiB per job: a worker pod's limit is worker.concurrency × this + 1 GiB = 7 GiB. The API pods
  # refuse larger jobs (422 job_too_large) against the same value, which is why it is shared.
  max_job_memory_bytes: 6442450944
  # On SIGTERM a worker stops claiming and finishes or releases its jobs within this time; the
  # worker pods' terminationGracePeriodSeconds is this + worker.graceMarginSeconds = 90.
  drain_seconds: 60
  # Batch jobs start only inside this window ("20:00-06:00", in `timeZone`); empty: always.
  batch_window: ""
  # Hosts callbacks may go to (empty: jobs with a callback_url are refused).
  callback_allowed_hosts: []
  log_json: true

# TZ of every pod, and the zone in which KEDA's query reads batch_window: the two must agree.
timeZone: UTC

# /metrics of every pod, on a port of its own (metrics_listen): no token asked there, so only the
# scraper should reach it (networkPolicy.metricsFrom). The pods carry prometheus.io annotations.
metrics:
  port: 9090

api:
  replicas: 2
  # CPU only: the memory request and limit are computed (max_ingest_memory_bytes + 1 GiB).
  cpu: 500m
  service:
    type: ClusterIP
    port: 80
  # Voluntary evictions (node drains) take at most this many API pods at once.
  maxUnavailable: 1
  nodeSelector: {}
  tolerations: []
  affinity: {}

worker:
  # Without KEDA; with KEDA the ScaledObject sets the count and the Deployment leaves it alone.
  replicas: 2
  # Jobs at once in one worker process (`worker --concurrency N`); each uses every core of the pod.
  concurrency: 1
  # CPU request: the cores one pod's jobs use.
  cpu: "4"
  # Added to drain_seconds for terminationGracePeriodSeconds: time to release jobs and close.
  graceMarginSeconds: 30
  maxUnavailable: 1
  nodeSelector: {}
  tolerations: []
  affinity: {}

# KEDA (keda.sh, installed in the cluster beforehand) scales the worker Deployment between
# minReplicas and maxReplicas on the jobs that need a worker (deploy/README.md): the claimable
# ones plus those running under a live lease, divided by worker.concurrency.
keda:
  enabled: false
  minReplicas: 0
  maxReplicas: 10
  # Seconds between two queries of the job store.
  pollingInterval: 15
  # Seconds with no job needing a worker before the last worker goes (1 → 0).
  cooldownPeriod: 300
  # Seconds the HPA waits before it removes workers (N → N-1): a job that ends is often followed by
  # the next one of a batch.
  scaleDownStabilizationSeconds: 300
  # The KEDA operator connects to PostgreSQL itself, from its own namespace. Empty name: the
  # database secret above, whose host must then resolve from there too (a full service name).
  connectionSecret:
    name: ""
    key: ""

networkPolicy:
  enabled: true
  # Where the job store is (egress to port 5432).
  postgresTo:
    - podSelector: { matchLabels: { app: postgres } }
  postgresPort: 5432
  # Where the S3 store is, and its port: by default public addresses on 443 (AWS). For a store in
  # the cluster, its pods' selector and port (9000 for MinIO).
  s3To:
    - ipBlock:
        cidr: 0.0.0.0/0
        except: [10.0.0.0/8, 172.16.0.0/12, 192.168.0.0/16, 100.64.0.0/10, 169.254.0.0/16, 127.0.0.0/8]
  s3Port: 443
  # Who may connect to the API port (empty: anyone; narrow it to your ingress controller).
  apiFrom: []
  # Who may scrape /metrics (empty: anyone; narrow it to Prometheus).
  metricsFrom: []
