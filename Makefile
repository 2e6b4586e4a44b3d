# Kaustika developer entry points.  `make demo` and `make test` work from a clean clone.
PYTHON ?= python3.11
VENV   := .venv
VPY    := $(VENV)/bin/python
PYTEST_ARGS ?=
# Test processes (pytest-xdist; --dist loadscope keeps a module's tests, and its fixtures, in
# one process).  Most tests keep one core busy, so two processes halve the suite's wall time
# on 2 cores (measured: 944 s -> 495 s); 1 runs the suite in one process.
PYTEST_WORKERS ?= 2
PYTEST_PARALLEL = $(if $(filter-out 1,$(PYTEST_WORKERS)),-n $(PYTEST_WORKERS) --dist loadscope)
BENCH_ARGS  ?=

.PHONY: venv scenes demo test test-core test-blender test-farm package bench test-compat clean

venv:
	@tools/setup_venv.sh $(VENV) $(PYTHON) requirements.txt

scenes: venv
	@$(VPY) scenes/build.py

demo: scenes
	@mkdir -p out
	$(VENV)/bin/kaustika render scenes/demo.blend -o out/demo.exr --time 60 --stats out/demo-stats.json
	@$(VPY) tools/exr_to_png.py out/demo.exr out/demo.png
	@echo "demo: wrote out/demo.exr and out/demo.png"

test: scenes
	$(VPY) -m pytest tests $(PYTEST_PARALLEL) $(PYTEST_ARGS)

test-core: venv
	$(VPY) -m pytest tests/core $(PYTEST_PARALLEL) $(PYTEST_ARGS)

test-blender: scenes
	$(VPY) -m pytest tests/blender $(PYTEST_PARALLEL) $(PYTEST_ARGS)

# The Flamenco job type on a real Manager and two Workers on loopback, submitted through the
# Manager's REST API (tests/blender/test_farm.py).  Not part of `make test`: give the binaries,
# built from Flamenco's source (README, "On a Flamenco farm"):
#   make test-farm FLAMENCO_MANAGER=/path/flamenco-manager FLAMENCO_WORKER=/path/flamenco-worker
test-farm: scenes
	@if [ -z "$(FLAMENCO_MANAGER)" ] || [ -z "$(FLAMENCO_WORKER)" ]; then \
		echo "test-farm: set FLAMENCO_MANAGER and FLAMENCO_WORKER to Flamenco's flamenco-manager and flamenco-worker"; exit 2; fi
	FLAMENCO_MANAGER="$(FLAMENCO_MANAGER)" FLAMENCO_WORKER="$(FLAMENCO_WORKER)" \
		$(VPY) -m pytest tests/blender/test_farm.py -k real_flamenco -rs $(PYTEST_ARGS)

# One extension zip per platform of blender_manifest.toml in dist/ (Blender's build
# --split-platforms; each validated by Blender's validator), wheels from tools/wheels.txt.
package: venv
	$(VPY) tools/package.py

# Benchmarks -> BENCHMARKS.md (about 15 minutes; e.g. BENCH_ARGS="--budget 10 --quick").
bench: scenes
	$(VPY) tools/bench.py $(BENCH_ARGS)

# Blender-facing tests on bpy 4.2 LTS (Python 3.11) and bpy 5.2 LTS (Python 3.13 built
# from Debian's source package, cached in ~/.cache/kaustika).  Not part of `make test`.
test-compat:
	tools/compat.sh

clean:
	rm -rf out dist .cache/references scenes/*.blend scenes/*.blend1 scenes/.build-stamp
