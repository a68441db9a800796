"""``python -m epidiff.bench --out DIR``: speed of every stage, end to end, and how it scales.

See :mod:`epidiff.bench.pipeline_bench`.
"""

from .pipeline_bench import main

if __name__ == "__main__":
    raise SystemExit(main())
