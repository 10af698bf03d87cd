# corridor: two commands on a fresh machine -- `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# CPU machines take the local CPU wheel of torch; on a CUDA machine run `make install CONSTRAINTS=`.
CONSTRAINTS ?= constraints-cpu.txt
PIP_FLAGS := $(if $(CONSTRAINTS),-c $(CONSTRAINTS))
DEMO_DIR ?= runs/demo

.PHONY: install test demo bench clean

$(BIN)/.installed: pyproject.toml $(CONSTRAINTS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip setuptools wheel
	$(BIN)/pip install --quiet $(PIP_FLAGS) -e '.[test]'
	touch $@

install: $(BIN)/.installed

test: install
	$(BIN)/python -m pytest -q

demo: install
	rm -rf $(DEMO_DIR)
	$(BIN)/corridor rollout --policy random --steps 2000 --seed 0 --out $(DEMO_DIR)/random
	$(BIN)/corridor dataset verify $(DEMO_DIR)/random
	$(BIN)/corridor dataset info $(DEMO_DIR)/random

bench: install
	$(BIN)/python benchmarks/bench_datasets.py

clean:
	rm -rf $(VENV) runs .pytest_cache
