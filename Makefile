# Quickstart targets. Each creates/updates its own virtual environment in .venv.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
CORE   := $(VENV)/.installed-core
STAMP  := $(VENV)/.installed

.PHONY: demo test lint venv clean

$(CORE): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check --upgrade pip
	$(PY) -m pip install -q --disable-pip-version-check --no-compile -e .
	@# pip byte-compiles on one core: do it on all of them instead (about 1 min less on 2 cores), except
	@# torch and its sympy/networkx where a later `make test` installed them (compiled on import).
	@# (`|| true`: a few packages ship files that do not compile; pip skips those silently too.)
	$(PY) -m compileall -qq -j 0 -x '/site-packages/(torch|sympy|networkx|mpmath)/' $(VENV)/lib || true
	touch $(CORE)

## The tests' extra (pytest, pytest-xdist and torch, the reference for the checkpoint reader);
## the demo does not need it, so `make demo` on a fresh machine does not install torch.
$(STAMP): $(CORE)
	$(PY) -m pip install -q --disable-pip-version-check --no-compile -e '.[test]'
	touch $(STAMP)

venv: $(STAMP)

## The main job: held-out synthetic endoscopy sequence -> descriptor + SIFT baselines -> tables, figures
demo: $(CORE)
	$(PY) -m ddl_jax.demo --out demo_out

## The test suite (CPU; about 9 minutes on a 2-core x86 VM, the test extra's installation included)
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile tests

## Style (ruff, pinned in the test extra): what CI checks before the tests
lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

clean:
	rm -rf $(VENV) demo_out .pytest_cache
