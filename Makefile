# The README's commands. Every target bootstraps .venv itself on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup test demo bench clean serve

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

test: $(STAMP)
	$(BIN)/python -m pytest

# R²LPL end to end (pipeline/demo.py, preset `demo`): scenarios, base planner, 3 rounds, round table, report.
demo: $(STAMP)
	$(BIN)/python -m r2lpl.pipeline.demo --store $(or $(R2LPL_STORE),runs)

# A local Prefect server + worker for the deployments in prefect.yaml (docs/serve.md); Ctrl-C stops both.
serve: $(STAMP)
	$(BIN)/python -m r2lpl.pipeline.serve --store $(or $(R2LPL_STORE),runs)

bench: $(STAMP)
	$(BIN)/python bench/sim_throughput.py
	$(BIN)/python bench/q_score.py
	$(BIN)/python bench/generate.py
	$(BIN)/python bench/fanout.py

clean:
	rm -rf $(VENV) runs .pytest_cache
