{{- /*
API pods: `serve --workers 0` (they run no jobs; the worker Deployment does). Memory: uploads being
decoded, max_ingest_memory_bytes, + 1 GiB (atlasmorph.apiMemory). /readyz answers 200 once the job
store answers and the built-in atlas is in place, /healthz whenever the process does.
*/ -}}
apiVersion: apps/v1
kind: Deployment
metadata:
  name: {{ include "atlasmorph.fullname" . }}-api
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
    app.kubernetes.io/component: api
spec:
  replicas: {{ .Values.api.replicas }}
  selector:
    matchLabels:
      {{- include "atlasmorph.selectorLabels" . | nindent 6 }}
      app.kubernetes.io/component: api
  template:
    metadata:
      labels:
        {{- include "atlasmorph.labels" . | nindent 8 }}
        app.kubernetes.io/component: api
      annotations:
        {{- include "atlasmorph.podAnnotations" . | nindent 8 }}
    spec:
      automountServiceAccountToken: false
      securityContext:
        {{- include "atlasmorph.podSecurityContext" . | nindent 8 }}
      {{- with .Values.imagePullSecrets }}
      imagePullSecrets:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      containers:
        - name: api
          image: {{ include "atlasmorph.image" . }}
          imagePullPolicy: {{ .Values.image.pullPolicy }}
          args: [serve, --workers, "0"]
          envFrom:
            - configMapRef:
                name: {{ include "atlasmorph.fullname" . }}
          env:
            {{- include "atlasmorph.secretEnv" . | nindent 12 }}
          ports:
            - name: http
              containerPort: 8080
            - name: metrics
              containerPort: {{ .Values.metrics.port }}
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 10
            failureThreshold: 3
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests:
              cpu: {{ .Values.api.cpu | quote }}
              memory: {{ include "atlasmorph.apiMemory" . }}
            limits:
              memory: {{ include "atlasmorph.apiMemory" . }}
          securityContext:
            {{- include "atlasmorph.containerSecurityContext" . | nindent 12 }}
          volumeMounts:
            {{- include "atlasmorph.volumeMounts" . | nindent 12 }}
      volumes:
        {{- include "atlasmorph.volumes" . | nindent 8 }}
      {{- with .Values.api.nodeSelector }}
      nodeSelector:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.api.tolerations }}
      tolerations:
        {{- toYaml . | nindent 8 }}
      {{- end }}
      {{- with .Values.api.affinity }}
      affinity:
        {{- toYaml . | nindent 8 }}
      {{- end }}
