# mcrl — the two commands a new user runs are `make demo` and `make test`; each installs what
# it needs (Debian packages, a Python venv for the independent test writers, libtorch from
# PyPI's torch wheel) by itself, idempotently.

SHELL := /bin/bash
ROOT := $(abspath .)
VENV := $(ROOT)/.venv
PY := $(VENV)/bin/python
export LIBTORCH := $(ROOT)/.cache/libtorch-2.11/torch
export LD_LIBRARY_PATH := $(LIBTORCH)/lib:$(LD_LIBRARY_PATH)
export MCRL_PYTHON := $(PY)
export MCRL_TORCH_PYTHONPATH := $(ROOT)/.cache/torch-py-2.11
export CARGO_TERM_COLOR ?= never
DEMO := $(ROOT)/demo
MCRL := $(ROOT)/target/release/mcrl
APT_BUILD_PACKAGES := cmake nasm
APT_PACKAGES := chromium
APT_CONTAINER_PACKAGES := docker.io docker-compose mmdebstrap

.PHONY: demo test build bench deps apt apt-build venv libtorch lint clean-demo parity-deps parity-fixtures \
	images apt-containers container-engine

## Debian packages: CMake and NASM build ingest's JPEG codec (libjpeg-turbo, from the source
## that turbojpeg-sys bundles, with its SIMD code); headless Chromium runs the page test.
install_missing = missing=""; for p in $(1); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq --no-install-recommends $$missing >/dev/null; \
	fi
apt-build:
	@$(call install_missing,$(APT_BUILD_PACKAGES))
apt: apt-build
	@$(call install_missing,$(APT_PACKAGES))

## Python venv with the independent MCAP/bag writers used by the tests.
venv: $(VENV)/.installed
$(VENV)/.installed: requirements-test.txt tests/fixtures/requirements.txt
	python3 -m venv $(VENV)
	$(PY) -m pip install -q --disable-pip-version-check --no-cache-dir -r requirements-test.txt
	touch $@

## libtorch 2.11 (CPU use of PyPI's torch==2.11.0 wheel, no Python deps) into .cache/.
libtorch:
	@bash scripts/libtorch.sh >/dev/null

deps: apt venv libtorch

## A container engine (Debian's docker.io, its compose and mmdebstrap for a local base image),
## and a running dockerd: started here if none answers, stopped when this make run ends
## (scripts/dockerd.sh); where none can run, the container tests skip and say why.
apt-containers:
	@$(call install_missing,$(APT_CONTAINER_PACKAGES))
container-engine: apt-containers
	@bash scripts/dockerd.sh --until-exit-of $$PPID

## Images without a registry (docker/README.md): a Debian base made by mmdebstrap, then mcrl:cpu,
## mcrl:trainer and mcrl-moto:5.2.7 from `make build`'s binaries; prints each image's size.
images: build container-engine venv
	bash scripts/images.sh

## PyPI's torch 2.11.0 + torchvision 0.26.0 (full wheels, ~4.6 GB) into .cache/ for the
## parity fixtures, the PyTorch export check in `make test` and the trainer benchmark.
parity-deps: venv
	@bash scripts/torch-py.sh >/dev/null

## Regenerates tests/parity/fixtures/ (golden outputs of PyTorch, read by the Rust tests).
parity-fixtures: parity-deps
	PYTHONPATH=$(MCRL_TORCH_PYTHONPATH) $(PY) tests/parity/make_golden.py

## Release binaries: target/release/mcrl, and target/release/mcrl-train (libtorch), which mcrl
## runs for train/embed/eval/serve. `make build FEATURES=torch,ballista` adds `mcrl cluster` and
## `mcrl sql --cluster` (Ballista and its gRPC stack, which nearly double the build).
## `cargo build --profile full --features torch` (target/full/, what the Docker images build)
## runs SQL over large stores several times faster and takes 29 instead of 18 min on two cores.
FEATURES ?= torch
build: apt-build libtorch
	cargo build --release --features $(FEATURES)
	@echo "built $(MCRL) and $(MCRL)-train"

## The whole test suite: unit tests, end-to-end tests with files from independent writers,
## the HTTP server, the page in headless Chromium, tiny training runs on CPU, and SQL on a
## Ballista scheduler and executor started on loopback.
## Without incremental caches: a full run compiles every crate once, and the caches would only
## add a gigabyte to target/debug (CI, a clean clone on a small disk, ran out of space).
test: export CARGO_INCREMENTAL ?= 0
## The container tests (tests/e2e/containers.rs) build the images from the debug binaries that
## this cargo test builds, not from `make build`'s: the release build would add ~18 min.
test: deps parity-deps container-engine
	cargo test --workspace --features mcrl/torch,mcrl/ballista

lint: apt-build
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets --features mcrl/torch,mcrl/ballista -- -D warnings

## The main job end to end on a local store: synthetic logs → ingest → SQL → train → embed →
## retrieval report → serve.
demo: build
	bash scripts/demo.sh

## Benchmarks; each prints a ratio against a baseline measured in the same run.
bench: build venv
	bash scripts/bench.sh

clean-demo:
	rm -rf $(DEMO)
