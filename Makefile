# Two entry points: `make run` (the web tool on the demo project) and `make test`.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
DEVSTAMP := $(VENV)/.installed-dev

.PHONY: run test install install-dev sysdeps browser-deps clean

run: install
	$(BIN)/sfl demo $(DEMO_ARGS)

test: install-dev
	$(BIN)/python -m pytest

# Debian's libusb is needed by open3d; installed only when missing and we are root.
sysdeps:
	@if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    (apt-get install -y --no-install-recommends libusb-1.0-0 >/dev/null 2>&1 || \
	     (apt-get update >/dev/null && apt-get install -y --no-install-recommends libusb-1.0-0 >/dev/null)); \
	  else echo "warning: libusb-1.0-0 is missing; install it (sudo apt-get install libusb-1.0-0)"; fi; \
	fi

browser-deps:
	@if ! command -v chromium >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = "0" ]; then \
	    (apt-get install -y --no-install-recommends chromium >/dev/null 2>&1 || \
	     (apt-get update >/dev/null && apt-get install -y --no-install-recommends chromium >/dev/null)); \
	  else echo "warning: chromium is missing; browser tests will be skipped"; fi; \
	fi

$(STAMP): pyproject.toml | sysdeps
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e .
	touch $(STAMP)

# The official AV2 scene flow evaluator, the oracle of the challenge-metric tests; --no-deps
# because it requires `open3d` (the CUDA build), whose module open3d-cpu already provides.
EVALUATOR := bucketed-scene-flow-eval==2.0.25

$(DEVSTAMP): $(STAMP)
	$(BIN)/pip install -q -e '.[dev]'
	$(BIN)/pip install -q --no-deps '$(EVALUATOR)'
	touch $(DEVSTAMP)

install: sysdeps $(STAMP)

install-dev: sysdeps browser-deps $(DEVSTAMP)

clean:
	rm -rf $(VENV) .pytest_cache
