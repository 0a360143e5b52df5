# One image for every matrpo-bus process of docker-compose.yml: the env server, the agents and
# the one-shot `config` step (the router is the official eclipse/zenoh image).
#   docker compose build            (or: docker build -t matrpo-bus .)
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The CPU build of torch first, from PyTorch's CPU wheel index: from PyPI, pip would pull the
# CUDA build (several GB) that these processes never use. pyproject.toml leaves torch unpinned
# (torch>=2.1), so the next step keeps this one.
ARG TORCH_SPEC=torch==2.13.0
RUN pip install "${TORCH_SPEC}" --index-url https://download.pytorch.org/whl/cpu

WORKDIR /app
COPY pyproject.toml README.md ./
COPY src ./src
RUN pip install .

# The run directory: docker-compose.yml mounts the `run` volume here.
RUN mkdir -p /matrpo/run
WORKDIR /matrpo
CMD ["python", "-m", "matrpo.launcher", "--help"]
