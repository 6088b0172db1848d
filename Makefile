# One-command entry points. `make demo` and `make test` create .venv on first use.
PYTHON ?= python3
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: install demo test lint bench clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	# torch first, pinned: the CPU build (a looser request could pull a multi-GB CUDA build)
	$(BIN)/pip install --quiet torch==2.13.0
	$(BIN)/pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/shapeminer demo

test: $(STAMP)
	$(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check miner_core flows tests
	$(BIN)/mypy

bench: $(STAMP)
	$(BIN)/shapeminer bench --suite synth
	$(BIN)/shapeminer bench --suite metrics
	$(BIN)/shapeminer bench --suite perturbed
	$(BIN)/shapeminer bench --suite geometry
	$(BIN)/shapeminer bench --suite features
	$(BIN)/shapeminer bench --suite acquire

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
