# Blender SSSR: the two commands the README promises.
#   make demo   render demo.blend's passes, run the SSSR chain, write out/demo/
#   make test   run the whole test suite
# Both create (once) and reuse the project venv in .venv with pinned versions.
SHELL := /bin/bash
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed-$(shell cat requirements.lock requirements.txt pyproject.toml | cksum | cut -d' ' -f1)
export PIP_CACHE_DIR ?= $(HOME)/.cache/pip

.PHONY: demo test test-fast venv bench study study-limit study-frame extension compile-times clean help
help:
	@echo "make demo   - render demo.blend and run SSSR on it (output in out/demo/)"
	@echo "make test   - run the test suite"
	@echo "make test-fast - the inner loop: every test but the Blender and slow ones (minutes, not the suite's quarter hour)"
	@echo "make bench  - per-stage timing benchmark (1920x1080 analytic frame)"
	@echo "make study  - accuracy-versus-time study (docs/accuracy.md, docs/accuracy.png; 2-9 min)"
	@echo "make study-limit - SSSR vs the screen-space limit and Cycles (docs/accuracy.md's limit section)"
	@echo "make study-frame - the finished frame (Composite) vs Cycles + OIDN on five scenes (docs/accuracy.md's Cycles section)"
	@echo "make extension - build the installable Blender extension zip in dist/"
	@echo "make compile-times - cold Numba compile of a sequence run, kernel by kernel"

venv: $(STAMP)
$(STAMP): requirements.txt requirements.lock pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "Python 3.11 not found: install it (Debian: apt-get install python3.11 python3.11-venv) or run make PYTHON=/path/to/python3.11"; exit 1; }
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info[:2]==(3,11) else 1)' || { echo "$(PYTHON) is not Python 3.11 (bpy 5.0.1 wheels exist only for 3.11): install python3.11 or pass PYTHON=..."; exit 1; }
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	@echo "Installing pinned packages into $(VENV) (bpy is a ~370 MB download the first time; cached in $(PIP_CACHE_DIR))"
	@$(PY) -m pip install -q --upgrade pip==26.3
	@$(PY) -m pip install -q -r requirements.lock
	@# core, sssr_addon and tools importable from anywhere (editable: the venv sees this checkout);
	@# setuptools' deprecation chatter is shown only if the install fails
	@$(PY) -m pip install -q --no-deps --no-build-isolation -e . >/dev/null 2>&1 || $(PY) -m pip install --no-deps --no-build-isolation -e .
	@rm -f $(VENV)/.installed-*; touch $@

demo: venv
	$(PY) -m sssr_addon.batch demo.blend --out out/demo --demo

test: venv
	$(PY) -m pytest -q tests

test-fast: venv
	$(PY) -m pytest -q -m "not blender and not slow" tests

bench: venv
	$(PY) -m tools.bench

study: venv
	$(PY) -m tools.study

study-limit: venv
	$(PY) -m tools.study_limit

study-frame: venv
	$(PY) -m tools.study_frame $(STUDY_FRAME_ARGS)

extension: venv
	$(PY) tools/build_extension.py

compile-times: venv
	$(PY) -m tools.compile_times

clean:
	rm -rf out dist build .pytest_cache
