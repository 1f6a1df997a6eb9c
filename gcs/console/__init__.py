"""The operator console: ``python -m gcs console`` (see gcs.console.server)."""
