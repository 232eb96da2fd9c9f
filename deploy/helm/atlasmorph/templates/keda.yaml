{{- if .Values.keda.enabled }}
{{- /*
KEDA scales the worker Deployment on the jobs that need a worker (atlasmorph.kedaQuery): one pod
per worker.concurrency of them, none while the count is 0 (activation above 0). The count includes
the jobs the workers are running, so a claim does not lower it and only a job that ends lets a
worker go.
*/ -}}
{{- $conn := .Values.keda.connectionSecret -}}
apiVersion: keda.sh/v1alpha1
kind: TriggerAuthentication
metadata:
  name: {{ include "atlasmorph.fullname" . }}-postgresql
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
spec:
  secretTargetRef:
    - parameter: connection
      name: {{ $conn.name | default .Values.secrets.database.name }}
      key: {{ $conn.key | default .Values.secrets.database.key }}
---
apiVersion: keda.sh/v1alpha1
kind: ScaledObject
metadata:
  name: {{ include "atlasmorph.fullname" . }}-worker
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
    app.kubernetes.io/component: worker
spec:
  scaleTargetRef:
    name: {{ include "atlasmorph.fullname" . }}-worker
  minReplicaCount: {{ .Values.keda.minReplicas }}
  maxReplicaCount: {{ .Values.keda.maxReplicas }}
  pollingInterval: {{ .Values.keda.pollingInterval }}
  cooldownPeriod: {{ .Values.keda.cooldownPeriod }}
  advanced:
    horizontalPodAutoscalerConfig:
      behavior:
        scaleDown:
          stabilizationWindowSeconds: {{ .Values.keda.scaleDownStabilizationSeconds }}
  triggers:
    - type: postgresql
      metadata:
        query: {{ include "atlasmorph.kedaQuery" . | quote }}
        targetQueryValue: {{ int64 .Values.worker.concurrency | quote }}
        activationTargetQueryValue: "0"
      authenticationRef:
        name: {{ include "atlasmorph.fullname" . }}-postgresql
{{- end }}
