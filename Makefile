# Setup and entry points. `make study` runs the whole study; `make test` runs the test suite.
# Both create .venv on first use. The CPU build of torch is installed first when the venv has no
# torch (a bare `torch` requirement would otherwise pull a multi-GB CUDA build); a torch you
# installed yourself into the venv is kept. Override TORCH_SPEC for another build. (2.13.0 is the CPU
# wheel this project's machines install offline; PyPI's newer x86-64 wheels are CUDA builds of several GB,
# and a torch upgrade moves the study's numbers: pin it on purpose, with the fingerprint test.)
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
# optional extras (pyproject.toml): openvino speeds the CPU backbone, screenshot takes docs/mlflow_compare.png;
# `make setup EXTRAS=` installs neither (the backbone then runs in torch, with a warning)
EXTRAS ?= openvino,screenshot
COMMA := ,
BIN := $(VENV)/bin
STAMP := $(VENV)/.truckvla-installed

.PHONY: setup study results test lint bench clean-data

# `make setup` leaves a tree on which `dvc repro` runs as it is: the logs accepted by retraining
# (data/retrain.dvc) come from the DVC remote, or, with none yet, the empty directory is committed to the
# DVC cache (else `dvc repro` stops on the missing data/retrain and `dvc status` finds it missing).
setup: $(STAMP) data/retrain

data/retrain: | $(STAMP)
	$(DVC) pull --quiet data/retrain.dvc 2>/dev/null || \
	  { mkdir -p data/retrain && $(DVC) commit --force --quiet data/retrain.dvc; }

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -c "import torch" 2>/dev/null || $(BIN)/python -m pip install --quiet "$(TORCH_SPEC)"
	$(BIN)/python -m pip install --quiet -e '.[dev$(if $(EXTRAS),$(COMMA)$(EXTRAS))]'
	$(BIN)/dvc config --local core.analytics false
	touch $(STAMP)

DVC := env PATH="$(abspath $(BIN)):$$PATH" $(abspath $(BIN))/dvc

study: setup
	@# the study flow (pipeline/flows.py): a `dvc repro --single-item` per stage, the sweep's members
	@# beside the SFT -> FVS -> eval chain; it records the study in MLflow and registers its FVS policy
	env PATH="$(abspath $(BIN)):$$PATH" PREFECT_SERVER_ANALYTICS_ENABLED=false \
	  PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS=120 $(BIN)/python -m pipeline.flows study
	@echo "Report: data/report/report.md (tables, Table III Truck-PDMS, figures and the paper-vs-this-run claims); make results writes docs/results.md from it."
	@echo "MLflow UI: $(BIN)/mlflow ui --backend-store-uri sqlite:///$(abspath .)/mlflow.db --host 127.0.0.1"

results: $(STAMP)  # docs/results.md and every picture the docs show, from the run (refused when out of date)
	env PATH="$(abspath $(BIN)):$$PATH" $(BIN)/python -m pipeline.results --pictures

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
