# The two commands of the README. Each does its own set-up on first use (scripts/setup.sh).
.PHONY: demo test setup bench clean

export MUJOCO_GL ?= egl
VENV := .venv
PY := $(VENV)/bin/python
OUT ?= out

setup:
	@bash scripts/setup.sh

demo: setup
	@$(VENV)/bin/keizoku demo --out $(OUT)

test: setup
	@$(PY) -m pytest -q -n 2 --dist loadgroup

bench: setup
	@$(VENV)/bin/keizoku bench all --json

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
