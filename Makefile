# banach — two commands on a fresh machine with only python3:
#   make run    creates .venv, installs banach, reproduces the thesis experiments into results/
#               (results/<name>/ per experiment and results/report.html)
#   make test   creates .venv, installs banach with its test extras, runs the test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
SOURCES := pyproject.toml constraints.txt $(shell find src -name '*.py' 2>/dev/null)

.PHONY: install run test test-full bench clean

$(STAMP): $(SOURCES)
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c constraints.txt ".[test,t1dm,dask,tune]"
	touch $(STAMP)

install: $(STAMP)

# every experiment into results/<name>/, then results/report.html
run: $(STAMP)
	$(BIN)/banach reproduce --out results --force

# the linter, then the unit tests, the quick-mode reproduction tests and the full-mode golden file;
# the slow full-mode claim tests are `make test-full`
test: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks
	$(BIN)/python -m pytest -q -n 2 -m "not slow" --durations=15

test-full: $(STAMP)
	$(BIN)/python -m pytest -q -m slow

bench: $(STAMP)
	$(BIN)/python -m pip install --quiet -c constraints.txt ".[test,t1dm,dask,tune,bench]"
	$(BIN)/python -m benchmarks

clean:
	rm -rf $(VENV) results
