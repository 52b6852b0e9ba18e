# The two set-up commands of the README. Both bootstrap .venv on a fresh machine.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: run test lint

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

## The main job: fly the paper's helix with the plant and the controller as two processes.
run: $(STAMP)
	$(VENV)/bin/amsitl sitl --out out/sitl

## The whole test suite: lint, the layering contracts (pyproject.toml), then pytest.
test: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/lint-imports --no-cache
	$(VENV)/bin/pytest -q
