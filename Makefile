# Quickstart targets. Each creates/updates its own virtual environment in .venv.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test venv clean

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check --upgrade pip
	$(PY) -m pip install -q --disable-pip-version-check --no-compile -e '.[test]'
	@# pip byte-compiles on one core: do it on all of them instead, except torch and its
	@# sympy/networkx (the tests' reference only; compiled on import). About 1 min less here.
	@# (`|| true`: a few packages ship files that do not compile; pip skips those silently too.)
	$(PY) -m compileall -qq -j 0 -x '/site-packages/(torch|sympy|networkx|mpmath)/' $(VENV)/lib || true
	touch $(STAMP)

venv: $(STAMP)

## The main job: held-out synthetic endoscopy sequence -> descriptor + SIFT baselines -> tables, figures
demo: $(STAMP)
	$(PY) -m ddl_jax.demo --out demo_out

## The test suite (CPU; 6.5-8 minutes on the slower of our 2-core VMs after installation)
test: $(STAMP)
	$(PY) -m pytest -q -n 2 --dist loadfile tests

clean:
	rm -rf $(VENV) demo_out .pytest_cache
