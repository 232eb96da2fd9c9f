{{/* Names and labels. */}}
{{- define "atlasmorph.fullname" -}}
{{- if contains .Chart.Name .Release.Name -}}
{{- .Release.Name | trunc 50 | trimSuffix "-" -}}
{{- else -}}
{{- printf "%s-%s" .Release.Name .Chart.Name | trunc 50 | trimSuffix "-" -}}
{{- end -}}
{{- end -}}

{{- define "atlasmorph.selectorLabels" -}}
app.kubernetes.io/name: {{ .Chart.Name }}
app.kubernetes.io/instance: {{ .Release.Name }}
{{- end -}}

{{- define "atlasmorph.labels" -}}
{{ include "atlasmorph.selectorLabels" . }}
app.kubernetes.io/version: {{ .Chart.AppVersion | quote }}
app.kubernetes.io/managed-by: {{ .Release.Service }}
app.kubernetes.io/part-of: atlasmorph
helm.sh/chart: {{ printf "%s-%s" .Chart.Name .Chart.Version }}
{{- end -}}

{{- define "atlasmorph.image" -}}
{{ .Values.image.repository }}:{{ .Values.image.tag | default .Chart.AppVersion }}
{{- end -}}

{{/* 1 GiB: room for the runtime, connections and buffers above what the service may reserve. */}}
{{- define "atlasmorph.headroomBytes" -}}1073741824{{- end -}}

{{/* A number from the values (YAML numbers arrive as float64) as an integer. */}}
{{- define "atlasmorph.int" -}}{{ int64 . }}{{- end -}}

{{/* A config value as the text of its ATLASMORPH_* variable: integers without an exponent, lists
comma-separated (Config::load's reading of the environment). */}}
{{- define "atlasmorph.envValue" -}}
{{- if kindIs "slice" . -}}{{ join "," . }}
{{- else if and (kindIs "float64" .) (eq (float64 (int64 .)) .) -}}{{ int64 . }}
{{- else -}}{{ . }}
{{- end -}}
{{- end -}}

{{/* The service's budgets; a key left out of `config` has the service's default
(Config::default(): 4 GiB of ingest memory, 8 GiB per job, 60 s of drain). */}}
{{- define "atlasmorph.ingestBytes" -}}{{ int64 (default 4294967296 .Values.config.max_ingest_memory_bytes) }}{{- end -}}
{{- define "atlasmorph.jobBytes" -}}{{ int64 (default 8589934592 .Values.config.max_job_memory_bytes) }}{{- end -}}
{{- define "atlasmorph.drainSeconds" -}}
{{- if hasKey .Values.config "drain_seconds" -}}{{ int64 .Values.config.drain_seconds }}{{- else -}}60{{- end -}}
{{- end -}}

{{/* Memory limits: the budget + 1 GiB, in MiB rounded up. API pods decode uploads and run no jobs
(max_ingest_memory_bytes); worker pods run `concurrency` jobs (concurrency × max_job_memory_bytes). */}}
{{- define "atlasmorph.mebibytes" -}}{{ div (add . 1048575) 1048576 }}Mi{{- end -}}
{{- define "atlasmorph.apiMemory" -}}
{{- include "atlasmorph.mebibytes" (add (include "atlasmorph.ingestBytes" .) (include "atlasmorph.headroomBytes" .)) -}}
{{- end -}}
{{- define "atlasmorph.workerMemory" -}}
{{- $jobs := mul (int64 .Values.worker.concurrency) (include "atlasmorph.jobBytes" .) -}}
{{- include "atlasmorph.mebibytes" (add $jobs (include "atlasmorph.headroomBytes" .)) -}}
{{- end -}}

{{/* Every pod: non-root as the image's user, the runtime's seccomp profile. */}}
{{- define "atlasmorph.podSecurityContext" -}}
runAsNonRoot: true
runAsUser: 10001
runAsGroup: 10001
fsGroup: 10001
seccompProfile:
  type: RuntimeDefault
{{- end -}}

{{/* Every container: nothing to escalate to, nothing to write outside /data and /tmp. */}}
{{- define "atlasmorph.containerSecurityContext" -}}
runAsNonRoot: true
runAsUser: 10001
allowPrivilegeEscalation: false
readOnlyRootFilesystem: true
privileged: false
capabilities:
  drop: [ALL]
{{- end -}}

{{/* The secrets' variables, from the Secrets named in the values. */}}
{{- define "atlasmorph.secretEnv" -}}
- name: ATLASMORPH_DATABASE_URL
  valueFrom:
    secretKeyRef:
      name: {{ required "secrets.database.name: the Secret holding the PostgreSQL URL" .Values.secrets.database.name }}
      key: {{ .Values.secrets.database.key }}
{{- if and .Values.blobs.url .Values.secrets.s3.name }}
- name: AWS_ACCESS_KEY_ID
  valueFrom:
    secretKeyRef:
      name: {{ .Values.secrets.s3.name }}
      key: {{ .Values.secrets.s3.accessKeyIdKey }}
- name: AWS_SECRET_ACCESS_KEY
  valueFrom:
    secretKeyRef:
      name: {{ .Values.secrets.s3.name }}
      key: {{ .Values.secrets.s3.secretAccessKeyKey }}
{{- end }}
{{- if .Values.secrets.callback.name }}
- name: ATLASMORPH_CALLBACK_SECRET
  valueFrom:
    secretKeyRef:
      name: {{ .Values.secrets.callback.name }}
      key: {{ .Values.secrets.callback.key }}
{{- end }}
{{- end -}}

{{/* Volumes: /data (scratch, or the shared blob folder without S3) and /tmp. */}}
{{- define "atlasmorph.volumes" -}}
- name: data
{{- if .Values.blobs.url }}
  emptyDir:
    sizeLimit: {{ .Values.scratch.sizeLimit }}
{{- else }}
  persistentVolumeClaim:
    claimName: {{ required "persistence.existingClaim: without blobs.url every pod must share one ReadWriteMany folder" .Values.persistence.existingClaim }}
{{- end }}
- name: tmp
  emptyDir:
    sizeLimit: 1Gi
{{- end -}}

{{- define "atlasmorph.volumeMounts" -}}
- name: data
  mountPath: /data
- name: tmp
  mountPath: /tmp
{{- end -}}

{{/* The pod annotations: a new ConfigMap rolls the pods; Prometheus finds /metrics. */}}
{{- define "atlasmorph.podAnnotations" -}}
checksum/config: {{ include (print $.Template.BasePath "/configmap.yaml") . | sha256sum }}
prometheus.io/scrape: "true"
prometheus.io/port: {{ .Values.metrics.port | quote }}
prometheus.io/path: /metrics
{{- end -}}

{{/*
The jobs that need a worker, for KEDA's postgresql trigger (migrations/0001_init.sql; times are
Unix milliseconds). Claimable, as in the claim of src/service/store/sql.rs: queued and due, or
running under an expired lease with attempts left, and not cancelled; with a batch_window, a queued
batch job (priority 1) only inside the window. Held: running under a live lease. The held ones are
counted too: a claimed job leaves the claimable set, and a count of claimable jobs alone would
scale away the workers that are running them.
*/}}
{{- define "atlasmorph.nowMs" -}}(EXTRACT(EPOCH FROM now()) * 1000)::bigint{{- end -}}

{{- define "atlasmorph.batchWindowSql" -}}
{{- $w := .Values.config.batch_window | default "" -}}
{{- if $w -}}
{{- if not (regexMatch "^([01][0-9]|2[0-3]):[0-5][0-9]-([01][0-9]|2[0-3]):[0-5][0-9]$" $w) -}}
{{- fail (printf "config.batch_window %q: the chart reads HH:MM-HH:MM in timeZone" $w) -}}
{{- end -}}
{{- $from := index (splitList "-" $w) 0 -}}
{{- $to := index (splitList "-" $w) 1 -}}
{{- $t := printf "(now() AT TIME ZONE '%s')::time" .Values.timeZone -}}
{{- if le $from $to -}}
{{ printf " AND (priority = 0 OR (%s >= TIME '%s' AND %s < TIME '%s'))" $t $from $t $to }}
{{- else -}}
{{ printf " AND (priority = 0 OR %s >= TIME '%s' OR %s < TIME '%s')" $t $from $t $to }}
{{- end -}}
{{- end -}}
{{- end -}}

{{- define "atlasmorph.claimableJobs" -}}
{{- $now := include "atlasmorph.nowMs" . -}}
cancel_requested = 0 AND ((state = 'queued' AND (not_before IS NULL OR not_before <= {{ $now }}){{ include "atlasmorph.batchWindowSql" . }}) OR (state = 'running' AND lease_until < {{ $now }} AND attempts < max_attempts))
{{- end -}}

{{- define "atlasmorph.heldJobs" -}}
state = 'running' AND lease_until >= {{ include "atlasmorph.nowMs" . }}
{{- end -}}

{{- define "atlasmorph.kedaQuery" -}}
SELECT COUNT(*) FROM jobs WHERE ({{ include "atlasmorph.claimableJobs" . }}) OR ({{ include "atlasmorph.heldJobs" . }})
{{- end -}}
