"""One module per ``python -m gcs`` subcommand; each keeps heavy imports inside ``run``."""
