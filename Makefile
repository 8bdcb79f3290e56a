# Set-up is two commands: `make demo` and `make test`. Both create the venv on first use.
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed
RUNS ?= runs
# the suite runs on this many pytest-xdist workers: its e2e tests wait on processes more than they compute
TEST_WORKERS ?= 2

.PHONY: venv demo test bench clean image image-base wheelhouse test-compose

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	# torch first, pinned to the CPU wheel on disk (a looser spec pulls a multi-GB CUDA build)
	$(BIN)/pip install -q torch==2.13.0
	$(BIN)/pip install -q -e '.[dev,plot,tensorboard,envs]'
	$(BIN)/python -m dnpg.kernels.warm  # compile the kernels once (numba's cache), not in the first run
	touch $(STAMP)

demo: venv
	$(BIN)/dnpg run scenarios/path-3-2-1.toml --out $(RUNS)/demo-3-2-1 --set train.rounds=100

test: venv
	$(BIN)/lint-imports  # the layers and contracts of pyproject.toml [tool.importlinter]
	$(BIN)/python -m pytest -q -m 'not slow' -n $(TEST_WORKERS) tests

bench: venv
	$(BIN)/python bench/learning.py

# ---- container image without a registry (tests/test_compose.py) ------------------------------------
# `make image`: a local base image from Debian packages (debootstrap, about 3 min, 300 MB), a wheelhouse
# filled on the host (torch 2.13.0 CPU from the local wheel), and the image from both. Everything it
# builds lives under build/ (git-ignored). With a registry, `docker build -t dnpg:latest .` is enough.
IMAGE ?= dnpg:latest
BASE_IMAGE ?= dnpg-base:bookworm
BUILD ?= build
MIRROR ?= $(shell awk '/^URIs:/ {print $$2; exit}' /etc/apt/sources.list.d/debian.sources 2>/dev/null || echo http://deb.debian.org/debian)

image-base:
	@docker image inspect $(BASE_IMAGE) >/dev/null 2>&1 && echo "$(BASE_IMAGE) exists" || { \
	  set -e; rm -rf $(BUILD)/rootfs; mkdir -p $(BUILD); \
	  nice -n 10 debootstrap --variant=minbase --include=python3,python3-venv,python3-pip,ca-certificates \
	    bookworm $(BUILD)/rootfs $(MIRROR); \
	  tar -C $(BUILD)/rootfs -c . | docker import -c 'ENV LANG=C.UTF-8' - $(BASE_IMAGE); \
	  rm -rf $(BUILD)/rootfs; }

wheelhouse: venv
	mkdir -p $(BUILD)/wheelhouse
	# every dependency as a wheel for this Python (the base image's is 3.11 too), and setuptools to build dnpg
	nice -n 10 $(BIN)/pip wheel -q --wheel-dir $(BUILD)/wheelhouse torch==2.13.0 setuptools wheel '.[envs]' 
	rm -rf $(BUILD)/lib $(BUILD)/bdist.*   # setuptools' in-tree build of dnpg: never reused stale

image: image-base wheelhouse
	nice -n 10 docker build -t $(IMAGE) --build-arg BASE_IMAGE=$(BASE_IMAGE) \
	  --build-arg TORCH_ARGS="--no-index --find-links /src/$(BUILD)/wheelhouse" \
	  --build-arg PIP_ARGS="--no-index --find-links /src/$(BUILD)/wheelhouse" .
	docker image prune -f --filter label=dnpg.stage=build   # the build stage (venv + wheelhouse copy)

# the compose test alone (it is skipped, with its reason, where no Docker engine answers or no image exists)
test-compose: venv
	$(BIN)/python -m pytest -q -m docker tests/test_compose.py

clean:
	rm -rf $(VENV) $(RUNS) .pytest_cache
