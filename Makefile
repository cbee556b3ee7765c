# Two entry points on a fresh machine with only Python and make:
#   make demo   - create .venv if needed, install, fly the closed-loop demo against the stand-in
#   make test   - create .venv if needed, install with test extras, run ruff and the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench paper clean

$(BIN)/python:
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip

$(STAMP): pyproject.toml | $(BIN)/python
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

demo: $(STAMP)
	$(BIN)/ibvs demo --out out/demo

paper: $(STAMP)
	$(BIN)/ibvs paper --out out/paper

test: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/python -m pytest

lint: $(STAMP)
	$(BIN)/ruff check .

bench: $(STAMP)
	$(BIN)/ibvs bench

clean:
	rm -rf $(VENV) out build *.egg-info
