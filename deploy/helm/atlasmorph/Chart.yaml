# The atlasmorph service on Kubernetes: API pods, worker pods that KEDA can scale from 0, a
# PostgreSQL job store and an S3 bucket for blobs, both run outside the chart (deploy/README.md).
apiVersion: v2
name: atlasmorph
description: Atlas-based subject-specific FE meshes as an HTTP service, with a worker fleet
type: application
# The chart's own version; appVersion is the crate's (Cargo.toml) and the default image tag.
version: 0.1.0
appVersion: "0.1.0"
kubeVersion: ">=1.25.0-0"
keywords: [finite-element, mesh, registration, medical-imaging]
