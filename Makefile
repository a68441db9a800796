# EpiDiffVO reproduction suite. `make reproduce` and `make test` create .venv from
# environment.lock when it is absent (or older than the lock file).
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
PROFILE ?= default

.PHONY: reproduce test lab bench speed ablation seeds lock clean-outputs

$(VENV)/.installed: environment.lock pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found (set PYTHON=/path/to/python3.11)"; exit 1; }
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade "pip>=24"
	$(PY) -m pip install --quiet -r environment.lock
	$(PY) -m pip install --quiet --no-deps --no-build-isolation -e .
	$(PY) -m ipykernel install --sys-prefix --name python3 --display-name "Python 3 (epidiff)" >/dev/null
	touch $@

reproduce: $(VENV)/.installed  ## run notebooks 01-07 on the embedded default (PROFILE=ci|default|paper), then the README's generated blocks from figures/
	$(PY) scripts/reproduce.py --profile $(PROFILE)
	$(PY) -m epidiff.plotting.readme

# The tests run in TEST_WORKERS processes (pytest-xdist), a module per process so that its
# fixtures are built once; each process takes its share of the cores (tests/conftest.py).
TEST_WORKERS ?= 2
test: $(VENV)/.installed  ## the linters and the test suite (what CI runs)
	$(VENV)/bin/lint-imports
	$(VENV)/bin/ruff check src tests scripts
	$(VENV)/bin/ruff format --check src tests scripts
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

lab: $(VENV)/.installed  ## JupyterLab on the project's environment
	$(VENV)/bin/jupyter lab --notebook-dir=notebooks

BENCH_ARGS ?= --device cpu --steps 3 --frames 12 --image-hw 240 320 --train-frames 40 --pairs 48 --val-pairs 16
bench: $(VENV)/.installed  ## GPU check of the paper path (BENCH_ARGS="--device cuda" on a GPU) -> figures/bench/, README speed tables
	$(PY) -m epidiff.bench.gpu_check --out outputs/bench/gpu_check $(BENCH_ARGS)
	mkdir -p figures/bench/gpu_check/plots
	cp outputs/bench/gpu_check/results.json outputs/bench/gpu_check/REPORT.md figures/bench/gpu_check/
	cp outputs/bench/gpu_check/plots/*.png figures/bench/gpu_check/plots/
	$(PY) -m epidiff.plotting.readme

SPEED_ARGS ?=
speed: $(VENV)/.installed  ## where the time of a pair goes, per row and stage (after make reproduce) -> figures/bench/stages/, README
	$(PY) -m epidiff.bench --out outputs/bench/stages $(SPEED_ARGS)
	mkdir -p figures/bench/stages
	cp outputs/bench/stages/bench.json outputs/bench/stages/BENCH.md outputs/bench/stages/bench.png figures/bench/stages/
	$(PY) -m epidiff.plotting.readme

ABLATION_ARGS ?=
ablation: $(VENV)/.installed  ## each departure of docs/DEVIATIONS.md switched back alone (after make reproduce) -> figures/ablation.*
	$(PY) scripts/ablation.py --profile $(PROFILE) --write-effects $(ABLATION_ARGS)

SEEDS_ARGS ?=
seeds: $(VENV)/.installed  ## stages 02-04 retrained from other seeds, Tables I and II again (after make reproduce) -> figures/seeds.*, REPORT.md
	$(PY) scripts/seeds.py --profile $(PROFILE) $(SEEDS_ARGS)
	$(PY) scripts/reproduce.py --profile $(PROFILE)
	$(PY) -m epidiff.plotting.readme

lock:  ## regenerate environment.lock from the current .venv
	$(PY) -m pip freeze --exclude-editable | sed 's/+cpu$$//' > environment.lock

clean-outputs:
	rm -rf outputs
