# Setup and entry points. `make study` runs the whole study; `make test` runs the test suite.
# Both create .venv on first use. The CPU build of torch is installed first when the venv has no
# torch (a bare `torch` requirement would otherwise pull a multi-GB CUDA build); a torch you
# installed yourself into the venv is kept. Override TORCH_SPEC for another build.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.truckvla-installed

.PHONY: setup study results test lint bench clean-data

setup: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	$(BIN)/dvc config --local core.analytics false
	touch $(STAMP)

DVC := env PATH="$(abspath $(BIN)):$$PATH" $(abspath $(BIN))/dvc

study: $(STAMP)
	@# the logs accepted by retraining (data/retrain.dvc): from the DVC remote, or none yet (the empty
	@# directory is committed to the DVC cache, else `dvc status`, and so `make results`, finds it missing)
	$(DVC) pull --quiet data/retrain.dvc 2>/dev/null || \
	  { mkdir -p data/retrain && $(DVC) commit --force --quiet data/retrain.dvc; }
	@# the study flow (pipeline/flows.py): a `dvc repro --single-item` per stage, the sweep's members
	@# beside the SFT -> FVS -> eval chain; it records the study in MLflow and registers its FVS policy
	env PATH="$(abspath $(BIN)):$$PATH" PREFECT_SERVER_ANALYTICS_ENABLED=false \
	  PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=120 $(BIN)/python -m pipeline.flows study
	@echo "Report: data/report/report.md (tables, Table III Truck-PDMS, figures and the paper-vs-this-run claims); make results writes docs/results.md from it."
	@echo "MLflow UI: $(BIN)/mlflow ui --backend-store-uri sqlite:///$(abspath .)/mlflow.db --host 127.0.0.1"

results: $(STAMP)  # docs/results.md from data/report/ (refused when the report is out of date)
	env PATH="$(abspath $(BIN)):$$PATH" $(BIN)/python -m pipeline.results

# pytest-xdist workers; which tests share a worker, and in what order, is in tests/conftest.py
TEST_WORKERS ?= 2

test: $(STAMP)
	$(BIN)/python -m pytest -n $(TEST_WORKERS) --dist loadgroup --no-loadscope-reorder

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	for script in bench/*.py; do echo "== $$script"; $(BIN)/python $$script || exit 1; done

clean-data:
	rm -rf data/raw data/windows data/splits
