{{- if .Values.networkPolicy.enabled }}
{{- $np := .Values.networkPolicy -}}
# Nothing in or out of an atlasmorph pod unless a policy below allows it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "atlasmorph.fullname" . }}-default-deny
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "atlasmorph.selectorLabels" . | nindent 6 }}
  policyTypes: [Ingress, Egress]
---
# Every pod: DNS (kube-dns), the PostgreSQL job store, the S3 store, and scrapes of /metrics.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "atlasmorph.fullname" . }}-stores-and-metrics
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "atlasmorph.selectorLabels" . | nindent 6 }}
  policyTypes: [Ingress, Egress]
  ingress:
    - ports: [{ protocol: TCP, port: {{ .Values.metrics.port }} }]
      {{- with $np.metricsFrom }}
      from:
        {{- toYaml . | nindent 8 }}
      {{- end }}
  egress:
    - to:
        - namespaceSelector: { matchLabels: { kubernetes.io/metadata.name: kube-system } }
          podSelector: { matchLabels: { k8s-app: kube-dns } }
      ports: [{ protocol: UDP, port: 53 }, { protocol: TCP, port: 53 }]
    - to:
        {{- toYaml $np.postgresTo | nindent 8 }}
      ports: [{ protocol: TCP, port: {{ $np.postgresPort }} }]
    {{- if .Values.blobs.url }}
    - to:
        {{- toYaml $np.s3To | nindent 8 }}
      ports: [{ protocol: TCP, port: {{ $np.s3Port }} }]
    {{- end }}
---
# API pods: the API port (from apiFrom, or anyone); no other egress.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "atlasmorph.fullname" . }}-api-ingress
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "atlasmorph.selectorLabels" . | nindent 6 }}
      app.kubernetes.io/component: api
  policyTypes: [Ingress]
  ingress:
    - ports: [{ protocol: TCP, port: 8080 }]
      {{- with $np.apiFrom }}
      from:
        {{- toYaml . | nindent 8 }}
      {{- end }}
---
# Callbacks: worker pods send a job's when it ends, API pods when a cancel ends a queued job or a
# batch. HTTP(S) to public addresses only, never to the cluster, the node network or the cloud
# metadata address (callback_allowed_hosts still decides which hosts).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: {{ include "atlasmorph.fullname" . }}-callbacks
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
spec:
  podSelector:
    matchLabels:
      {{- include "atlasmorph.selectorLabels" . | nindent 6 }}
  policyTypes: [Egress]
  egress:
    - to:
        - ipBlock:
            cidr: 0.0.0.0/0
            except: [10.0.0.0/8, 172.16.0.0/12, 192.168.0.0/16, 100.64.0.0/10, 169.254.0.0/16, 127.0.0.0/8]
      ports: [{ protocol: TCP, port: 80 }, { protocol: TCP, port: 443 }]
{{- end }}
