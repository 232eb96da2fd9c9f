{{- /*
The service configuration of every pod, as ATLASMORPH_* variables (Config::load reads one per key;
a key the binary does not know is never read, where a TOML file with it would be refused), plus the
S3 client's AWS_* variables and TZ. The Secrets' variables are set in the Deployments.
*/ -}}
{{- $fixed := dict "listen" "0.0.0.0:8080" "metrics_listen" (printf "0.0.0.0:%d" (int64 .Values.metrics.port)) "data_dir" "/data" -}}
{{- if .Values.blobs.url }}{{ $_ := set $fixed "blob_url" .Values.blobs.url }}{{ end -}}
{{- $config := mustMergeOverwrite (deepCopy .Values.config) $fixed -}}
apiVersion: v1
kind: ConfigMap
metadata:
  name: {{ include "atlasmorph.fullname" . }}
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
data:
  {{- range $key, $value := $config }}
  {{ printf "ATLASMORPH_%s" (upper $key) }}: {{ include "atlasmorph.envValue" $value | quote }}
  {{- end }}
  TZ: {{ .Values.timeZone | quote }}
  {{- if .Values.blobs.url }}
  AWS_REGION: {{ .Values.blobs.region | quote }}
  {{- with .Values.blobs.endpoint }}
  AWS_ENDPOINT_URL: {{ . | quote }}
  {{- end }}
  {{- if .Values.blobs.allowHttp }}
  AWS_ALLOW_HTTP: "true"
  {{- end }}
  {{- end }}
