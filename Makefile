# The README's commands. Every target bootstraps .venv itself on a fresh machine.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: setup test browser demo bench clean serve

setup: $(STAMP)

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test,bench]'
	touch $(STAMP)

test: $(STAMP) browser
	$(BIN)/python -m pytest --durations=15

# The report test opens the page in a real headless browser. Where none is on PATH and this is
# a Debian machine we may install on, take chromium from the distribution; otherwise that one
# test skips and says why.
browser:
	@command -v chromium >/dev/null 2>&1 || command -v chromium-browser >/dev/null 2>&1 || \
	  command -v google-chrome >/dev/null 2>&1 || \
	  { [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1 && \
	    (apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1 || \
	     (apt-get update -qq >/dev/null 2>&1 && apt-get install -y -qq --no-install-recommends chromium >/dev/null 2>&1)) \
	    && echo "installed chromium for the report's browser test"; } || \
	  echo "no headless browser: the report's browser test will skip"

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
	$(BIN)/python bench/catalog.py
	$(BIN)/python bench/planner.py
	$(BIN)/python bench/retrieve.py
	$(BIN)/python bench/micro.py
	$(BIN)/python bench/importer.py

clean:
	rm -rf $(VENV) runs .pytest_cache
