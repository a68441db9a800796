"""``python -m epidiff.bench.gpu_check``: runs :func:`epidiff.bench.gpu_check.cli.main`."""

from .cli import main

if __name__ == "__main__":
    raise SystemExit(main())
