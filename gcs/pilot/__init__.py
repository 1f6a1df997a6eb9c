"""The closed-loop pilot behind ``python -m gcs fly``: :mod:`loop` (the fly loop and hover rules),
:mod:`pipeline` (frame -> depth -> view -> action), :mod:`vehicle` (telemetry, presence, move
completion), :mod:`heuristic` (the free-space baseline) and :mod:`summary` (JSON and plot)."""
