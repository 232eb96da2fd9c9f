{{- /*
Worker pods: `worker --concurrency N`. Memory: N jobs of max_job_memory_bytes + 1 GiB
(atlasmorph.workerMemory); job_memory_budget_bytes left at 0 takes the cgroup's limit minus 1 GiB,
which is exactly the N jobs. On SIGTERM a worker stops claiming and finishes or releases its jobs
within drain_seconds: the grace period is longer by worker.graceMarginSeconds, so the kubelet's
SIGKILL never cuts a drain short. Workers take no connections but /metrics (metrics_listen): the
probes use that port.
*/ -}}
{{- $drain := int64 (include "atlasmorph.drainSeconds" .) -}}
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ include "atlasmorph.fullname" . }}-worker
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
spec:
  {{- if not .Values.keda.enabled }}
  replicas: {{ .Values.worker.replicas }}
  {{- end }}
  selector:
    matchLabels:
      {{- include "atlasmorph.selectorLabels" . | nindent 6 }}
      app.kubernetes.io/component: worker
  template:
    metadata:
      labels:
        {{- include "atlasmorph.labels" . | nindent 8 }}
        app.kubernetes.io/component: worker
      annotations:
        {{- include "atlasmorph.podAnnotations" . | nindent 8 }}
    spec:
      terminationGracePeriodSeconds: {{ add $drain .Values.worker.graceMarginSeconds }}
      automountServiceAccountToken: false
      securityContext:
        {{- include "atlasmorph.podSecurityContext" . | nindent 8 }}
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      containers:
        - name: worker
          image: {{ include "atlasmorph.image" . }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          args: [worker, --concurrency, {{ int64 .Values.worker.concurrency | quote }}]
          envFrom:
            - configMapRef:
                name: {{ include "atlasmorph.fullname" . }}
          env:
            {{- include "atlasmorph.secretEnv" . | nindent 12 }}
          ports:
            - name: metrics
              containerPort: {{ .Values.metrics.port }}
          # Ready: /metrics answers, which needs the job store. Alive: the port takes connections
          # (a store outage must not restart every worker).
          readinessProbe:
            httpGet:
              path: /metrics
              port: metrics
            periodSeconds: 30
            failureThreshold: 3
          livenessProbe:
            tcpSocket:
              port: metrics
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests:
              cpu: {{ .Values.worker.cpu | quote }}
              memory: {{ include "atlasmorph.workerMemory" . }}
            limits:
              memory: {{ include "atlasmorph.workerMemory" . }}
          securityContext:
            {{- include "atlasmorph.containerSecurityContext" . | nindent 12 }}
          volumeMounts:
            {{- include "atlasmorph.volumeMounts" . | nindent 12 }}
      volumes:
        {{- include "atlasmorph.volumes" . | nindent 8 }}
      {{- with .Values.worker.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.worker.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.worker.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
