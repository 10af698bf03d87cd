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

EXPERT ?= deadly-corridor-appo

demo: install
	rm -rf $(DEMO_DIR)
	# 1. expert data: 2 Ray actors play the committed APPO expert into a sharded dataset
	$(BIN)/corridor rollout --policy $(EXPERT) --steps 3000 --workers 2 --envs-per-worker 4 --seed 0 --out $(DEMO_DIR)/expert
	$(BIN)/corridor dataset verify $(DEMO_DIR)/expert
	$(BIN)/corridor dataset info $(DEMO_DIR)/expert
	# 2. a short M-SAT Decision Transformer training (tiny preset), then 10 evaluation episodes
	$(BIN)/corridor train --data $(DEMO_DIR)/expert --out $(DEMO_DIR)/msat --variant msat --preset tiny --eval-episodes 0
	$(BIN)/corridor eval --model $(DEMO_DIR)/msat --episodes 10 --workers 2 --summary
	# 3. the teacher and the floor on the same episodes
	$(BIN)/corridor eval --model $(EXPERT) --episodes 10 --workers 2 --summary
	$(BIN)/corridor eval --model random --episodes 10 --workers 2 --summary
	@echo "demo done: dataset, run and results under $(DEMO_DIR)"

bench: install
	$(BIN)/python benchmarks/bench_datasets.py
	$(BIN)/python benchmarks/bench_rollout.py --policy $(EXPERT)
	test -d $(DEMO_DIR)/expert || $(MAKE) demo
	$(BIN)/python benchmarks/bench_training.py --data $(DEMO_DIR)/expert

clean:
	rm -rf $(VENV) runs .pytest_cache
