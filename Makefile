# Two commands do all the set-up on a new machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: install demo test bench lint format clean

$(STAMP): pyproject.toml constraints.txt
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[all]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(PY) -m lf_bench.cli reproduce --out results
	@echo "Next: lf-bench suite --out results/suite runs every method on every condition (docs/benchmark.md)."

test: $(STAMP)
	$(PY) -m pytest -q -n auto   # one process per core (pytest-xdist)

bench: $(STAMP)
	$(PY) -m pytest -q -m slow
	$(PY) benchmarks/run_all.py

lint: $(STAMP)
	$(PY) -m ruff check lf_env safety_filters perception lf_bench tests examples benchmarks
	$(PY) -m ruff format --check lf_env safety_filters perception lf_bench tests examples benchmarks

format: $(STAMP)
	$(PY) -m ruff format lf_env safety_filters perception lf_bench tests examples benchmarks
	$(PY) -m ruff check --fix lf_env safety_filters perception lf_bench tests examples benchmarks

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
