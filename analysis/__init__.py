"""Figure and table generators for the docs (run as ``python -m analysis.NAME`` from the checkout).

Unlike ``bench/`` (timings), these read results and fly evaluations to make the docs' figures
and tables; they may import every package (``sim`` and ``gcs`` together), and no program imports
them (``pyproject.toml``'s import contracts). They are not shipped in the wheel."""
