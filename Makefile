# corridor: two commands on a fresh machine -- `make demo` and `make test`.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
# CPU machines take the local CPU wheel of torch; on a CUDA machine run `make install CONSTRAINTS=`.
CONSTRAINTS ?= constraints-cpu.txt
PIP_FLAGS := $(if $(CONSTRAINTS),-c $(CONSTRAINTS))
DEMO_DIR ?= runs/demo
DEMO_PORT ?= 8765
DEMO_TOKEN ?= demo-token-not-for-production

.PHONY: install test demo bench clean

$(BIN)/.installed: pyproject.toml $(CONSTRAINTS)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip setuptools wheel
	$(BIN)/pip install --quiet $(PIP_FLAGS) -e '.[test]'
	touch $@

install: $(BIN)/.installed

# test files run in TEST_WORKERS processes, each on its own cores (tests/conftest.py): 1 runs them in this one
TEST_WORKERS ?= 2

test: install
	$(BIN)/python -m pytest -q --durations=15 $(if $(filter-out 1,$(TEST_WORKERS)),-n $(TEST_WORKERS) --dist loadfile)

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
	# 4. the service: register the model, start the server, play one episode through its session API
	#    (the DT over the session's WebSocket stream, the expert with an HTTP request per step)
	$(BIN)/corridor models import $(DEMO_DIR)/msat --name demo-msat --home $(DEMO_DIR)/home
	CORRIDOR_HOME=$(DEMO_DIR)/home CORRIDOR_PORT=$(DEMO_PORT) CORRIDOR_TOKENS='{"$(DEMO_TOKEN)": "write"}' \
	  $(BIN)/corridor serve > $(DEMO_DIR)/server.log 2>&1 & pid=$$!; \
	  $(BIN)/corridor play --url http://127.0.0.1:$(DEMO_PORT) --token $(DEMO_TOKEN) --model demo-msat --wait 120 --stream; rc=$$?; \
	  $(BIN)/corridor play --url http://127.0.0.1:$(DEMO_PORT) --token $(DEMO_TOKEN) --model $(EXPERT) || rc=1; \
	  $(BIN)/python -c "import httpx; httpx.get('http://127.0.0.1:$(DEMO_PORT)/ui').raise_for_status()" || rc=1; \
	  echo "dashboard of the demo server: http://127.0.0.1:$(DEMO_PORT)/ui  (token $(DEMO_TOKEN))"; \
	  kill -TERM $$pid; wait $$pid 2>/dev/null; exit $$rc
	@echo "demo done: dataset, run and results under $(DEMO_DIR)"
	@echo "serve it yourself:  CORRIDOR_HOME=$(DEMO_DIR)/home $(BIN)/corridor serve    (prints a token; API docs at http://127.0.0.1:8000/docs)"
	@echo "dashboard:          http://127.0.0.1:8000/ui   (enter that token)"
	@echo "play an episode:    CORRIDOR_TOKEN=<token> $(BIN)/corridor play --model demo-msat [--stream]"

bench: install
	$(BIN)/python benchmarks/bench_datasets.py
	$(BIN)/python benchmarks/bench_rollout.py --policy $(EXPERT)
	test -d $(DEMO_DIR)/expert || $(MAKE) demo
	$(BIN)/python benchmarks/bench_training.py --data $(DEMO_DIR)/expert
	$(BIN)/python benchmarks/bench_serving.py --seconds 5
	$(BIN)/python benchmarks/bench_batching.py --seconds 5

clean:
	rm -rf $(VENV) runs .pytest_cache
