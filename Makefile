# Two set-up commands: `make demo` and `make test`. Both build .venv on a fresh machine.
PYTHON ?= python3.11
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo test venv clean

$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null 2>&1 || { echo "error: $(PYTHON) not found (set PYTHON=...)"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# The CPU wheel lies on local disk; a bare `torch` would pull a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[dev]'
	@$(PY) -c "import open3d" 2>/dev/null || { \
	  echo "open3d cannot import: installing Debian's libusb-1.0-0"; \
	  apt-get update -qq && apt-get install -y -qq libusb-1.0-0; }
	$(PY) -c "import cv2, pycolmap, open3d, torch; print('environment ok: torch', torch.__version__, 'pycolmap', pycolmap.__version__)"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/xrefine-sfm demo

test: $(STAMP)
	$(PY) -m pytest -q $(PYTEST_ARGS)

clean:
	rm -rf $(VENV)
