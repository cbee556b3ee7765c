# Two entry points on a fresh machine with only Python and make:
#   make demo   - create .venv if needed, install, fly the closed-loop demo against the stand-in
#   make test   - create .venv if needed, install with test extras, run ruff and the test suite
PYTHON ?= python3
VENV   ?= .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test lint bench paper fuzz clean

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

# The long fuzz campaign: FUZZ_SECONDS per target (tests/fuzz/targets.py), crashes kept in
# out/fuzz/. CI runs a short one as part of the test suite.
FUZZ_SECONDS ?= 600
fuzz: $(STAMP)
	mkdir -p out/fuzz
	for t in $$($(BIN)/python -c "from tests.fuzz.targets import TARGETS; print(' '.join(TARGETS))"); do \
		$(BIN)/python -m tests.fuzz.run $$t -max_total_time=$(FUZZ_SECONDS) -timeout=5 \
			-rss_limit_mb=2048 -artifact_prefix=out/fuzz/$$t- || exit 1; \
	done

bench: $(STAMP)
	$(BIN)/ibvs bench

clean:
	rm -rf $(VENV) out build *.egg-info
