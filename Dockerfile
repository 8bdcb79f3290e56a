# One image for every dnpg process; docker-compose.yml runs it once per role with a different command.
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1

# torch first, pinned to the CPU build (the default index would pull a multi-GB CUDA build)
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

WORKDIR /opt/dnpg
COPY pyproject.toml README.md ./
COPY dnpg ./dnpg
COPY agent ./agent
COPY coordinator ./coordinator
COPY envserver ./envserver
COPY topologies ./topologies
COPY scenarios ./scenarios
RUN pip install .

# the run directory (config.toml, run.json, metrics.jsonl, summary.json, logs/) lives on a volume
VOLUME /run/dnpg
ENTRYPOINT ["dnpg"]
CMD ["--help"]
