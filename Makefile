# The two commands of the README. Each sets up everything it needs on a fresh machine.
#   make run   -> create .venv, install, start the service on its embedded defaults
#   make test  -> create .venv, install with test extras, lint, type-check, run the tests
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-$(shell cat pyproject.toml | sha256sum | cut -c1-12)

.PHONY: run test install lint clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	# torch first, pinned, so that nothing pulls a CUDA build
	$(BIN)/python -m pip install --quiet torch==2.13.0
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	rm -f $(VENV)/.installed-* && touch $(STAMP)

install: $(STAMP)

run: $(STAMP)
	$(BIN)/hpinn serve

lint: $(STAMP)
	$(BIN)/ruff check hpinn app tests migrations benchmarks examples
	$(BIN)/ruff format --check hpinn app tests migrations benchmarks examples
	$(BIN)/mypy
	$(BIN)/lint-imports

# The tests run torch (and MKL/OpenBLAS) on one thread: the test process, the servers and the
# training children it spawns share the machine's cores, and MKL's nested OpenMP (a batched
# torch.linalg.solve inside torch's own parallel loop) was seen spinning for minutes on an
# oversubscribed 2-core machine. Tests that are about threads set their count explicitly.
test: lint
	OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 $(BIN)/python -m pytest $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
