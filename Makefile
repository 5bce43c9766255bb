# Relief — every target bootstraps .venv itself on a fresh machine.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: run test bench bytecode kernels firmware clean help

help:  ## list the targets
	@grep -E '^[a-z-]+:.*##' $(MAKEFILE_LIST) | sed 's/:.*##/\t/'

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

# Byte-compile the project's own modules: with PYTHONDONTWRITEBYTECODE=1 (set on some machines, this one
# included) Python never writes them itself, and every daemon, worker and CLI process then compiles
# server/, algorithms/ and drivers/ from source again (0.6 CPU-s of a 2-s start). Stale files are
# ignored by Python (it checks the source's mtime), so this only ever saves time.
bytecode:  ## byte-compile the project's modules (make run and make test do it first)
	$(BIN)/python -m compileall -q -j 0 algorithms server drivers bench >/dev/null

# Compile the numba kernels (algorithms.kernels.warm_up) into numba's cache once, before any test or daemon needs them: the
# first compile after a change of a kernel costs tens of CPU-seconds, and processes that found no cache
# at once (the test run, a daemon's workers) would each compile them. Afterwards this loads the cache (~1 s).
# numba checks only a kernel's own file: one that calls another module's kernel (algorithms/normals/_kernels.py) keeps
# its old compiled code after that module changed, so a change of any kernel source since the last run empties the
# cache next to the modules first (a cache under NUMBA_CACHE_DIR is left to its owner).
KERNEL_SOURCES := $(wildcard algorithms/*kernel*.py algorithms/normals/*kernel*.py)
KERNELS_STAMP := $(VENV)/.kernels
kernels: $(STAMP)  ## compile the numba kernels (solvers, foil) into their cache (make run and make test do it first)
	@if [ ! -e $(KERNELS_STAMP) ] || [ -n "$$(find $(KERNEL_SOURCES) -newer $(KERNELS_STAMP))" ]; then \
	  find algorithms -path '*/__pycache__/*' -name '*.nb[ic]' -delete; fi
	$(BIN)/python -c "from algorithms.kernels import warm_up; print(f'numba kernels ready in {warm_up():.1f} s')"
	@touch $(KERNELS_STAMP)

run: $(STAMP) bytecode kernels  ## start the daemon on 127.0.0.1 with the simulated ring24 station
	$(BIN)/relief serve

test: $(STAMP) bytecode kernels  ## run the whole test suite
	$(BIN)/python -m pytest -q

bench: $(STAMP)  ## run the benchmarks (prints tables, writes bench/results/*.json)
	$(BIN)/python -m bench

firmware:  ## build the LED-controller firmware and its host tests
	$(MAKE) -C firmware

clean:  ## remove .venv and the build outputs
	rm -rf $(VENV) build *.egg-info
	$(MAKE) -C firmware clean
