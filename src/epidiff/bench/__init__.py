"""Benchmarks of the suite's components (each a ``python -m epidiff.bench.<name>`` script)."""
