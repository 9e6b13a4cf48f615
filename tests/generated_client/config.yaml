# openapi-python-client's configuration for tests/service_generated_client.rs.
# The pictures are PNG bytes: read them as the generator reads any bytes.
content_type_overrides:
  image/png: application/octet-stream
# No formatter is installed beside the generator; its default hook would warn.
post_hooks: []
