# Every target installs what is missing into .venv first, so a fresh machine needs only Python 3.11.
PY ?= python3.11
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.ldpd-installed
export LITELLM_LOCAL_MODEL_COST_MAP := True
export OMP_NUM_THREADS ?= 1

.PHONY: install run test bench fidelity device-check clean

$(BIN)/python:
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip

# Reinstall when the dependency declarations change.
$(STAMP): $(BIN)/python pyproject.toml requirements/litellm.txt
	$(BIN)/pip install -q --require-hashes --no-deps -r requirements/litellm.txt
	$(BIN)/pip install -q -e ".[test]"
	touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/python -m ldpd.run experiment=demo

test: $(STAMP)
	$(BIN)/python -m pytest tests

bench: $(STAMP)
	$(BIN)/python -m ldpd.bench

fidelity: $(STAMP)
	$(BIN)/python -m ldpd.fidelity

# The batched backend on a GPU: torch-on-GPU vs numpy equality, then decisions/s (minutes).
device-check: $(STAMP)
	$(BIN)/python -m ldpd.bench.devicecheck --device cuda

clean:
	rm -rf $(VENV) outputs multirun
