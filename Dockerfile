# One image for every dnpg process; docker-compose.yml runs it once per role with a different command.
#
# With a registry (the defaults):  docker build -t dnpg:latest .
# Without one (`make image`):      a base image made with debootstrap and a wheelhouse filled on the host:
#   docker build -t dnpg:latest --build-arg BASE_IMAGE=dnpg-base:bookworm \
#     --build-arg TORCH_ARGS="--no-index --find-links /src/build/wheelhouse" \
#     --build-arg PIP_ARGS="--no-index --find-links /src/build/wheelhouse" .
#
# The packages are installed into a venv in a build stage; the image gets the venv only (never the wheelhouse).
ARG BASE_IMAGE=python:3.11-slim

FROM ${BASE_IMAGE} AS build
LABEL dnpg.stage=build
# where torch comes from: the CPU wheel index by default (PyPI's default build pulls multi-GB CUDA libraries)
ARG TORCH_ARGS="--index-url https://download.pytorch.org/whl/cpu"
# where everything else comes from (default: PyPI)
ARG PIP_ARGS=""
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
COPY . /src
RUN python3 -m venv /opt/venv \
 && /opt/venv/bin/pip install -q $TORCH_ARGS torch==2.13.0 \
 && /opt/venv/bin/pip install -q $PIP_ARGS "/src[envs]"

FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 PATH=/opt/venv/bin:$PATH \
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
COPY --from=build /opt/venv /opt/venv
WORKDIR /opt/dnpg
COPY scenarios ./scenarios
COPY topologies ./topologies
# the run directory (config.toml, run.json, metrics.jsonl, summary.json, checkpoints/) lives on a volume
VOLUME /run/dnpg
ENTRYPOINT ["dnpg"]
CMD ["--help"]
