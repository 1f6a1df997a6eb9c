"""Mean Safe Flight evaluation: seeded runs from fixed start poses, baselines, tables and plots.

:mod:`runner` flies policies in the simulator env (through the Gymnasium registry) and records
every run; :mod:`report` writes the JSON, the markdown table and the figures.
"""
