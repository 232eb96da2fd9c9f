apiVersion: v1
kind: Service
metadata:
  name: {{ include "atlasmorph.fullname" . }}
  labels:
    {{- include "atlasmorph.labels" . | nindent 4 }}
    app.kubernetes.io/component: api
spec:
  type: {{ .Values.api.service.type }}
  selector:
    {{- include "atlasmorph.selectorLabels" . | nindent 4 }}
    app.kubernetes.io/component: api
  ports:
    - name: http
      port: {{ .Values.api.service.port }}
      targetPort: http
