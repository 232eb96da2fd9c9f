# atlasmorph on Kubernetes: an API Deployment (serve --workers 0) and a worker Deployment, sharing
# a PostgreSQL job store and a ReadWriteMany volume for blobs (until an object-store blob backend
# lands, every pod must see the same /data). Scale the workers to the number of nodes you can fill:
# each job uses every core of its pod.
#
# Memory: each container's limit is what the service may reserve, plus 1 GiB for the runtime,
# connections and buffers (tests/deploy.rs checks the sums):
#   API pod     max_ingest_memory_bytes (uploads being decoded; it runs no jobs)
#   worker pod  workers x max_job_memory_bytes (POST /v1/jobs refuses a job estimated above it)
# A pod that both serves and computes (`serve` with workers) needs the sum of both.
#
# Security: non-root (uid 10001, the image's user), read-only root file system (the service
# writes only under /data; /tmp is an emptyDir), no privilege escalation, every capability
# dropped, no service-account token. The NetworkPolicies deny everything but DNS, PostgreSQL,
# the API port, and callbacks (workers' and the API's) to public addresses (callback_allowed_hosts still
# decides which hosts).
apiVersion: v1
kind: Secret
metadata: { name: atlasmorph }
stringData:
  database-url: postgres://atlasmorph:CHANGE-ME@postgres:5432/atlasmorph
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata: { name: atlasmorph-data }
spec:
  accessModes: [ReadWriteMany]
  resources: { requests: { storage: 200Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: atlasmorph-api }
spec:
  replicas: 2
  selector: { matchLabels: { app: atlasmorph-api } }
  template:
    metadata: { labels: { app: atlasmorph-api, part-of: atlasmorph } }
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: api
          image: atlasmorph:0.1.0
          args: [serve, --workers, "0"]
          env:
            - { name: ATLASMORPH_DATABASE_URL, valueFrom: { secretKeyRef: { name: atlasmorph, key: database-url } } }
            - { name: ATLASMORPH_DATA_DIR, value: /data }
            # 3 GiB: the limit below is this + 1 GiB.
            - { name: ATLASMORPH_MAX_INGEST_MEMORY_BYTES, value: "3221225472" }
            # POST /v1/jobs refuses jobs estimated above the workers' budget (same value there).
            - { name: ATLASMORPH_MAX_JOB_MEMORY_BYTES, value: "6442450944" }
          ports: [{ containerPort: 8080 }]
          readinessProbe: { httpGet: { path: /readyz, port: 8080 } }
          livenessProbe: { httpGet: { path: /healthz, port: 8080 } }
          resources: { requests: { cpu: 500m, memory: 1Gi }, limits: { memory: 4Gi } }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities: { drop: [ALL] }
          volumeMounts:
            - { name: data, mountPath: /data }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - { name: data, persistentVolumeClaim: { claimName: atlasmorph-data } }
        - { name: tmp, emptyDir: { sizeLimit: 1Gi } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: atlasmorph-worker }
spec:
  replicas: 4
  selector: { matchLabels: { app: atlasmorph-worker } }
  template:
    metadata: { labels: { app: atlasmorph-worker, part-of: atlasmorph } }
    spec:
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: { type: RuntimeDefault }
      containers:
        - name: worker
          image: atlasmorph:0.1.0
          args: [worker]
          env:
            - { name: ATLASMORPH_DATABASE_URL, valueFrom: { secretKeyRef: { name: atlasmorph, key: database-url } } }
            - { name: ATLASMORPH_DATA_DIR, value: /data }
            - { name: ATLASMORPH_WORKERS, value: "1" }
            # 6 GiB per job: the limit below is workers x this + 1 GiB. The API pods check jobs
            # against their own max_job_memory_bytes: the same value is set there.
            - { name: ATLASMORPH_MAX_JOB_MEMORY_BYTES, value: "6442450944" }
          resources: { requests: { cpu: "4", memory: 7Gi }, limits: { memory: 7Gi } }
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities: { drop: [ALL] }
          volumeMounts:
            - { name: data, mountPath: /data }
            - { name: tmp, mountPath: /tmp }
      volumes:
        - { name: data, persistentVolumeClaim: { claimName: atlasmorph-data } }
        - { name: tmp, emptyDir: { sizeLimit: 1Gi } }
---
apiVersion: v1
kind: Service
metadata: { name: atlasmorph }
spec:
  selector: { app: atlasmorph-api }
  ports: [{ port: 80, targetPort: 8080 }]
---
# Nothing in or out of an atlasmorph pod unless a policy below allows it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata: { name: atlasmorph-default-deny }
spec:
  podSelector: { matchLabels: { part-of: atlasmorph } }
  policyTypes: [Ingress, Egress]
---
# Every pod: DNS (kube-dns) and the PostgreSQL job store.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata: { name: atlasmorph-dns-and-store }
spec:
  podSelector: { matchLabels: { part-of: atlasmorph } }
  policyTypes: [Egress]
  egress:
    - to:
        - namespaceSelector: { matchLabels: { kubernetes.io/metadata.name: kube-system } }
          podSelector: { matchLabels: { k8s-app: kube-dns } }
      ports: [{ protocol: UDP, port: 53 }, { protocol: TCP, port: 53 }]
    - to:
        - podSelector: { matchLabels: { app: postgres } }
      ports: [{ protocol: TCP, port: 5432 }]
---
# API pods: the API port from anywhere (narrow `from` to your ingress controller); no other egress.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata: { name: atlasmorph-api-ingress }
spec:
  podSelector: { matchLabels: { app: atlasmorph-api } }
  policyTypes: [Ingress]
  ingress:
    - ports: [{ protocol: TCP, port: 8080 }]
---
# Callbacks: worker pods send a job's when it ends, API pods when a cancel ends a queued job or a
# batch. HTTP(S) to public addresses only, never to the cluster, the node network or the cloud
# metadata address. No ingress.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata: { name: atlasmorph-callbacks }
spec:
  podSelector: { matchLabels: { part-of: atlasmorph } }
  policyTypes: [Egress]
  egress:
    - to:
        - ipBlock:
            cidr: 0.0.0.0/0
            except: [10.0.0.0/8, 172.16.0.0/12, 192.168.0.0/16, 100.64.0.0/10, 169.254.0.0/16, 127.0.0.0/8]
      ports: [{ protocol: TCP, port: 80 }, { protocol: TCP, port: 443 }]
