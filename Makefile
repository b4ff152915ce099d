# The two set-up commands of the README. Both create .venv and install what they need.
#   make demo   - the main job: the shield pipeline on the embedded benchmark
#   make test   - the test suite (make test-integration: the installed wheel and a browser, slower)
# TORCH_SPEC is installed first so that `torch` resolves to a local CPU build instead of a CUDA wheel;
# GPU users override it, e.g. `make demo TORCH_SPEC="torch==2.5.1 --index-url ..."`.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test test-integration lint install clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet $(TORCH_SPEC)
	$(BIN)/python -m pip install --quiet -e ".[dev]"
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(BIN)/vla-shield demo

test: $(STAMP)
	$(BIN)/python -m pytest -q

# the wheel in a fresh venv runs the smoke demo outside the checkout; a headless browser opens the report
test-integration: $(STAMP)
	$(BIN)/python -m pytest -q -m integration

lint: $(STAMP)
	$(BIN)/ruff check src tests benchmarks
	$(BIN)/ruff format --check src tests benchmarks

clean:
	rm -rf $(VENV) runs
