# The few commands a person types. `make test` and `make demo` each run their setup first, so
# each works alone on a fresh clone. `make demo` installs what the package needs to run
# (setup-run); `make setup`, `test`, `bench` and `lint` add the dev and ray extras on top
# (pytest, ruff, mypy, duckdb, pandas, ray, ...). Each part is installed once (a stamp file).
PY        ?= python3
VENV      ?= .venv
BIN       := $(VENV)/bin
STAMP     := $(VENV)/.ctl-installed
DEV_STAMP := $(VENV)/.ctl-installed-dev
# The CPU build of PyTorch that lies on this machine's disk; a plain `torch` pulls a CUDA build.
TORCH     ?= torch==2.13.0

.PHONY: setup setup-run test demo bench lint clean

setup: $(DEV_STAMP)

setup-run: $(STAMP)

$(STAMP): pyproject.toml
	@if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then \
	  if [ "$$(id -u)" = 0 ]; then \
	    echo "setup: installing libusb-1.0-0 (needed by open3d)"; \
	    (apt-get update -qq && apt-get install -y -qq libusb-1.0-0) >/dev/null || \
	      { echo "setup: apt-get install libusb-1.0-0 failed"; exit 1; }; \
	  else \
	    echo "setup: open3d needs libusb-1.0-0: run 'sudo apt-get install -y libusb-1.0-0'"; \
	    exit 1; \
	  fi; \
	fi
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q $(TORCH)
	$(BIN)/pip install -q -e .
	@touch $(STAMP)

$(DEV_STAMP): $(STAMP)
	$(BIN)/pip install -q -e '.[dev,ray]'
	@touch $(DEV_STAMP)

test: setup
	$(BIN)/python -m pytest -q

# One pipeline file and one command line: change the settings there.
DEMO_PIPELINE ?= sim
DEMO_ARGS     ?= --duration 45 --routes 4 --split bag --seeds 3 --budget quick
demo: setup-run
	$(BIN)/python -m ctl_data.demo --pipeline $(DEMO_PIPELINE) --out demo $(DEMO_ARGS)

bench: setup
	$(BIN)/python -m bench.run

lint: setup
	$(BIN)/ruff check ctl_data tests bench experiments tools
	$(BIN)/mypy

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
