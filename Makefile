# Two entry points: `make serve` (start the service on the bundled default model) and `make test`.
# Both create the virtual environment and install what they need on a fresh Debian machine.

PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
APT_PACKAGES := libosmesa6 prometheus openssl chromium chromium-driver
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
export PYOPENGL_PLATFORM ?= osmesa

.PHONY: serve test test-reliability reliability-md test-fast lint eval-data system-deps venv clean

serve: $(STAMP)
	$(VENV)/bin/pvit6d serve

# The default run: everything but the reliability suite (9 to 12 minutes on 2 cores).
test: system-deps $(STAMP)
	$(VENV)/bin/ruff check .
	$(PY) -m pytest -q -m "not reliability"

# The reliability suite (tests/reliability, about 10 minutes on 2 cores; .ci/run runs it after `make
# test`); then RELIABILITY.md is rendered from the figures it recorded.
test-reliability: system-deps $(STAMP)
	$(PY) -m pytest -q -m reliability tests/reliability
	$(PY) -m tests.reliability.figures

reliability-md: $(STAMP)
	$(PY) -m tests.reliability.figures --write RELIABILITY.md

# Everything but the slow and reliability suites (for a quick local check).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not reliability"

lint: $(STAMP)
	$(VENV)/bin/ruff check .

venv: $(STAMP)

# The held-out renderings the figures in README.md and TRAINING.md are measured on (six sets of 300 images),
# and the two sets of 400 that `pvit6d calibrate` makes the thresholds on, rendered into data/ (about 12
# minutes on 2 cores; the same seeds render the same images). Then e.g. `pvit6d evaluate data/test_lmo
# --split test --json`.
LMO_MODELS ?= ../shared/data/lmo/models
TABLE := --layout tabletop --distractors-per-image 4 12 --table-upright 0.6
PACKED := $(TABLE) --objects-per-image 6 11 --table-footprint outline --cluster-probability 1.0 \
	--table-cluster-spread 0.15 10
SYNTH = PYOPENGL_PLATFORM=osmesa $(VENV)/bin/pvit6d synth
eval-data: $(STAMP)
	test -d data/demo_models || $(VENV)/bin/pvit6d demo-objects data/demo_models
	$(SYNTH) $(LMO_MODELS) data/test_lmo --images 300 --split test --seed 1001
	$(SYNTH) $(LMO_MODELS) data/shifted_lmo --images 300 --split test --seed 3001 --style shifted
	$(SYNTH) $(LMO_MODELS) data/table_test_lmo --images 300 --split test --seed 1011 $(TABLE)
	$(SYNTH) $(LMO_MODELS) data/demo_models data/packed_test --images 300 --split test --seed 1013 $(PACKED)
	$(SYNTH) data/demo_models data/test_demo --images 300 --split test --seed 1002
	$(SYNTH) data/demo_models data/shifted_demo --images 300 --split test --seed 3002 --style shifted
	$(SYNTH) $(LMO_MODELS) data/calib_lmo --images 400 --split test --seed 4001
	$(SYNTH) data/demo_models data/calib_demo --images 400 --split test --seed 4002

# torch 2.14.1 + torchvision 0.29.1: timm (a test/bench dependency) needs torchvision, and this pair
# installs from the local disk here; the CPU-only torch 2.13.0 is enough for serving alone.
$(STAMP): pyproject.toml requirements-dev.lock
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c requirements-dev.lock torch==2.14.1 torchvision==0.29.1
	$(PY) -m pip install -q -c requirements-dev.lock -e '.[train,render,bench,test]'
	touch $@

system-deps:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  $(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq --no-install-recommends $$missing; \
	fi

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache
