# openapi-python-client settings for tests/contract/client_flow.py. The generator types only
# application/octet-stream (and JSON, text) bodies; these downloads are files all the same.
content_type_overrides:
  application/gzip: application/octet-stream
  image/png: application/octet-stream
