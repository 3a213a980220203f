# Two commands: `make run` opens the app, `make test` runs every test (browser tests included).
# Each one first sets up whatever is missing: system packages (Debian/Ubuntu, as root),
# a virtual environment in .venv with the CPU build of torch, and the package itself.
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
ARGS   ?=

.PHONY: run test bench system clean

run: $(STAMP) system
	$(PY) app.py $(ARGS)

# Two pytest processes (pytest-xdist), one test file each at a time: 535 s against 709 s in one on
# 2 cores (2026-12-23); the browser tests wait on Chromium's software rendering as much as they compute.
test: $(STAMP) system
	$(PY) -m pytest -n 2 --dist loadfile $(ARGS)

bench: $(STAMP) system
	$(PY) bench/run_all.py

# open3d needs libusb at import; the browser tests need Debian's chromium (no browser download
# is possible or wanted). Only installs what is missing, only as root with apt-get.
system:
	@missing=""; \
	ldconfig -p 2>/dev/null | grep -q libusb-1.0 || missing="$$missing libusb-1.0-0"; \
	command -v chromium >/dev/null 2>&1 || missing="$$missing chromium"; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	    echo "installing system packages:$$missing"; \
	    (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing) >/tmp/pvra-viz-apt.log 2>&1 \
	      || { tail -20 /tmp/pvra-viz-apt.log; echo "could not install:$$missing"; exit 1; }; \
	  else \
	    echo "missing system packages:$$missing (install them with your package manager)"; \
	  fi; \
	fi

# torch==2.13.0 first: pip then takes the CPU wheel; letting the range in pyproject.toml pick
# would pull a multi-GB CUDA build.
$(STAMP): pyproject.toml
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

clean:
	rm -rf $(VENV)
