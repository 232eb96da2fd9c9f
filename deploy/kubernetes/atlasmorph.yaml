# atlasmorph on Kubernetes: an API Deployment (serve --workers 0) and a worker Deployment, sharing
# a PostgreSQL job store and a ReadWriteMany volume for blobs (until an object-store blob backend
# lands, every pod must see the same /data). Scale the workers to the number of nodes you can fill:
# each job uses every core of its pod.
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
    metadata: { labels: { app: atlasmorph-api } }
    spec:
      containers:
        - name: api
          image: atlasmorph:0.1.0
          args: [serve, --workers, "0"]
          env:
            - { name: ATLASMORPH_DATABASE_URL, valueFrom: { secretKeyRef: { name: atlasmorph, key: database-url } } }
          ports: [{ containerPort: 8080 }]
          readinessProbe: { httpGet: { path: /readyz, port: 8080 } }
          livenessProbe: { httpGet: { path: /healthz, port: 8080 } }
          resources: { requests: { cpu: 500m, memory: 512Mi }, limits: { memory: 2Gi } }
          volumeMounts: [{ name: data, mountPath: /data }]
      volumes: [{ name: data, persistentVolumeClaim: { claimName: atlasmorph-data } }]
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: atlasmorph-worker }
spec:
  replicas: 4
  selector: { matchLabels: { app: atlasmorph-worker } }
  template:
    metadata: { labels: { app: atlasmorph-worker } }
    spec:
      terminationGracePeriodSeconds: 30
      containers:
        - name: worker
          image: atlasmorph:0.1.0
          args: [worker]
          env:
            - { name: ATLASMORPH_DATABASE_URL, valueFrom: { secretKeyRef: { name: atlasmorph, key: database-url } } }
          resources: { requests: { cpu: "4", memory: 2Gi }, limits: { memory: 4Gi } }
          volumeMounts: [{ name: data, mountPath: /data }]
      volumes: [{ name: data, persistentVolumeClaim: { claimName: atlasmorph-data } }]
---
apiVersion: v1
kind: Service
metadata: { name: atlasmorph }
spec:
  selector: { app: atlasmorph-api }
  ports: [{ port: 80, targetPort: 8080 }]
