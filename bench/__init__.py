"""Benchmarks (scripts run as ``python bench/NAME.py`` or ``python -m bench.NAME``).

No module here may share a name with a top-level package (``sim``, ``gcs``, ``edge``, ``shared``):
run as a script, ``bench/`` is first on ``sys.path`` and would shadow it."""
