# Quickstart: `make demo` and `make test` do all set-up (system packages, .venv) on a fresh machine.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.phrvla-installed
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
LINT_PATHS := phrvla tests pipelines

.PHONY: demo test lint format bench sysdeps clean-demo

# FFmpeg shared libraries for torchcodec (lerobot's video decoder); OSMesa for MuJoCo's CPU rendering (Meta-World).
sysdeps:
	@if ! ldconfig -p | grep -q 'libavcodec\.so'; then \
		echo "installing FFmpeg libraries (apt-get)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq --no-install-recommends ffmpeg; \
	fi
	@if ! ldconfig -p | grep -q 'libOSMesa'; then \
		echo "installing OSMesa (apt-get)"; \
		$(SUDO) apt-get update -qq && $(SUDO) apt-get install -y -qq --no-install-recommends libosmesa6; \
	fi

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11) and "phrvla needs Python 3.11 (lerobot 0.4.4)")'
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[dev]"
	@touch $(STAMP)

demo: sysdeps $(STAMP)
	$(VENV)/bin/phrvla-pipeline pipelines/demo.toml

test: sysdeps $(STAMP) lint
	$(VENV)/bin/pytest -q

lint: $(STAMP)
	$(VENV)/bin/ruff check $(LINT_PATHS)
	$(VENV)/bin/ruff format --check $(LINT_PATHS)

format: $(STAMP)
	$(VENV)/bin/ruff check --fix $(LINT_PATHS)
	$(VENV)/bin/ruff format $(LINT_PATHS)

bench: sysdeps $(STAMP)
	$(PY) -m phrvla.bench precompute --size tiny
	$(PY) -m phrvla.bench precompute --size base --rounds 2
	$(PY) -m phrvla.bench layout
	$(PY) -m phrvla.bench strided
	$(PY) -m phrvla.bench train --steps 5 --rounds 3
	$(PY) -m phrvla.bench train --steps 5 --rounds 3 --target-shape base

clean-demo:
	rm -rf outputs/demo stores/demo-*.zarr
