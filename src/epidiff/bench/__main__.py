"""``python -m epidiff.bench``: where the time of a pair goes, per row and stage (:mod:`epidiff.bench.stages`).

The wider pipeline benchmark (time against the number of correspondences and the sequence
length, DDIM against DDPM sampling) is ``python -m epidiff.bench.pipeline_bench``.
"""

from .stages import main

if __name__ == "__main__":
    raise SystemExit(main())
