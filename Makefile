# pbhw: the two README commands are `make eval` (set up + run the main job on the sim rig: the
# default 25-trial evaluation with the shipped trained policies) and `make test` (set up +
# lint + type check + the whole test suite). `make demo` is the closed-loop reaching demo.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
export MUJOCO_GL ?= egl

.PHONY: setup eval demo test lint typecheck pytest bench clean

$(STAMP): pyproject.toml
	python3 -m venv $(VENV)
	# The CPU build of torch first (a local wheel on this machine kind); the project's own
	# torch requirement is then already satisfied and no multi-GB CUDA build is downloaded.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

setup: $(STAMP)

eval: setup
	$(VENV)/bin/pbhw eval

demo: setup
	$(VENV)/bin/pbhw demo

# The import contracts (pyproject's [tool.importlinter]) run on a copy with the installed layout:
# sim/, drivers/ and calibration/ under pbhw/, as the build maps them.
lint: setup
	$(VENV)/bin/ruff check .
	$(PY) .ci/sizes.py
	rm -rf build/importlint && mkdir -p build/importlint/pbhw
	cp -r pbhw/. build/importlint/pbhw/ && cp -r sim build/importlint/pbhw/sim
	cp -r drivers build/importlint/pbhw/drivers && cp -r calibration build/importlint/pbhw/calibration
	cd build/importlint && PYTHONPATH=. "$(CURDIR)/$(VENV)/bin/lint-imports" --no-cache "$(CURDIR)/pyproject.toml"
	cd build/importlint && PYTHONPATH=. "$(CURDIR)/$(VENV)/bin/python" "$(CURDIR)/.ci/import_cycles.py"

# The build maps sim/, drivers/ and calibration/ under pbhw.*; mypy checks a link tree with
# that layout so it sees the same module names as the installed package.
typecheck: setup
	rm -rf build/typecheck && mkdir -p build/typecheck/pbhw
	cp -rs "$(CURDIR)/pbhw/." build/typecheck/pbhw/
	ln -s "$(CURDIR)/sim" build/typecheck/pbhw/sim
	ln -s "$(CURDIR)/drivers" build/typecheck/pbhw/drivers
	ln -s "$(CURDIR)/calibration" build/typecheck/pbhw/calibration
	cd build/typecheck && "$(CURDIR)/$(VENV)/bin/mypy" --config-file "$(CURDIR)/pyproject.toml" -p pbhw

pytest: setup
	$(VENV)/bin/pytest

test: lint typecheck pytest

bench: setup
	$(VENV)/bin/pbhw bench control --json out/bench/control.json
	$(VENV)/bin/pbhw bench sim --json out/bench/sim.json
	$(VENV)/bin/pbhw bench render --json out/bench/render.json

clean:
	rm -rf build out .mypy_cache .ruff_cache .pytest_cache
