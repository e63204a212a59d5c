# r3-pipeline: every target sets itself up (virtual environment in .venv).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
export DAGSTER_HOME ?= $(CURDIR)/.dagster
export R3_DATA ?= $(CURDIR)/data

.PHONY: install demo test bench results ui clean cluster-up cluster-down

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[dev]'
	mkdir -p $(DAGSTER_HOME) && test -f $(DAGSTER_HOME)/dagster.yaml || cp deploy/dagster.yaml $(DAGSTER_HOME)/dagster.yaml
	$(BIN)/r3 warm-up  # numba kernels compiled into their caches once (about a minute)
	touch $@

install: $(VENV)/.installed

demo: export R3_PRESET ?= tiny
demo: install  ## simulate the tiny preset, materialize everything (full training), print the metric tables
	$(BIN)/r3 materialize
	$(BIN)/r3 metrics --source logs
	$(BIN)/r3 metrics --source release
	@echo ""
	@echo "Outputs: tables, models and metric tables under $(R3_DATA); raw logs in $(R3_DATA)/raw;"
	@echo "run history in $(DAGSTER_HOME). Browse them with: make ui  (http://127.0.0.1:3000)"

test: install  ## the test suite (tiny presets, real Dagster instances, the real release)
	$(BIN)/pytest -q

bench: install  ## benchmarks, written to bench/results.md
	$(BIN)/python bench/run.py

RESULTS := metric_table_blocked.md metric_table_paper.md roc_blocked.png roc_paper.png nuisance_leakage.md \
           metric_intervals_blocked.md metric_intervals_paper.md metric_intervals.csv \
           training_curves_blocked.png declared_detector.md declared_detector.csv declared_detector.png

results: install  ## the release's metric tables (full training) into docs/results: what is stale or missing, then a copy
	$(BIN)/r3 materialize --select 'release/*' --stale
	for f in $(RESULTS); do cp $(R3_DATA)/release/$$f docs/results/$$f; done
	@echo "docs/results: $(RESULTS) from $(R3_DATA)/release"

ui: install  ## the Dagster UI on 127.0.0.1:3000
	$(BIN)/dagster dev -h 127.0.0.1 -p 3000 -w workspace.yaml

cluster-up: install  ## PostgreSQL, Redis and two Celery workers on loopback (state in .cluster/)
	deploy/cluster/cluster.sh up

cluster-down:  ## stop them (data kept in .cluster/)
	deploy/cluster/cluster.sh down

clean:
	rm -rf $(VENV) .pytest_cache
