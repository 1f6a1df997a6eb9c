"""Benchmarks (scripts run as ``python bench/NAME.py``; a package only so mypy names ``bench.sim``
apart from the ``sim`` package)."""
