{{- /* Node drains evict at most maxUnavailable pods of each role at once (a number, so that a
role scaled to one pod, or to none by KEDA, never blocks a drain). */ -}}
{{- range $role := list "api" "worker" }}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: {{ include "atlasmorph.fullname" $ }}-{{ $role }}
  labels:
    {{- include "atlasmorph.labels" $ | nindent 4 }}
    app.kubernetes.io/component: {{ $role }}
spec:
  maxUnavailable: {{ (index $.Values $role).maxUnavailable }}
  selector:
    matchLabels:
      {{- include "atlasmorph.selectorLabels" $ | nindent 6 }}
      app.kubernetes.io/component: {{ $role }}
{{- end }}
