# Two commands a new user needs: `make demo` and `make test`. Both build .venv when missing.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
TORCH   := torch==2.13.0

.PHONY: demo test test-slow test-all bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	# torch first, pinned: a bare `pip install torch` pulls a multi-GB CUDA build.
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/coteach launch --config configs/demo.yaml
	# then the default weights shipped with coteach on a real pair (synthetic if ../shared/data is absent)
	$(BIN)/coteach infer --example --out runs/demo-flow

# two tiers: `make test` (a few minutes: every test but those marked slow) and the slow integration tier
test: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow" --durations=5 tests

test-slow: $(STAMP)
	$(BIN)/python -m pytest -q -m slow --durations=10 tests

test-all: $(STAMP)
	$(BIN)/python -m pytest -q tests

bench: $(STAMP)
	$(BIN)/python benchmarks/model_speed.py

clean:
	rm -rf $(VENV) runs build *.egg-info
