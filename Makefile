# Relief — every target bootstraps .venv itself on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench firmware clean help

help:  ## list the targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*##/\t/'

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

run: $(STAMP)  ## start the daemon on 127.0.0.1 with the simulated ring24 station
	$(BIN)/relief serve

test: $(STAMP)  ## run the whole test suite
	$(BIN)/python -m pytest -q

bench: $(STAMP)  ## run the benchmarks (prints tables, writes bench/results/*.json)
	$(BIN)/python -m bench

firmware:  ## build the LED-controller firmware and its host tests
	$(MAKE) -C firmware

clean:  ## remove .venv and the build outputs
	rm -rf $(VENV) build *.egg-info
	$(MAKE) -C firmware clean
