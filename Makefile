# Two entry points: `make demo` and `make test`.  Both create .venv when it is
# missing and (re)install the project into it when pyproject.toml changes;
# `make test` also installs the system packages its tests need when they are
# missing (.ci/test-packages.sh, Debian, as root; silent when all are there).
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV ?= .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.fusepose-installed

.PHONY: demo test test-packages bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $@

demo: $(STAMP)
	$(BIN)/fusepose demo

test: $(STAMP) test-packages
	$(BIN)/python -m pytest -q

test-packages:
	@bash .ci/test-packages.sh

bench: $(STAMP)
	for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) .cache .pytest_cache
