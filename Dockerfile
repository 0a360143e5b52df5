# One image for every matrpo-bus process of docker-compose.yml: the env server, the agents and
# the one-shot `config` and `access` steps (the router is the official eclipse/zenoh image).
#   docker compose build            (or: docker build -t matrpo-bus .)
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# The CPU build of torch first: from PyPI, pip would pull the CUDA build (several GB) that these
# processes never use. Where PyTorch's CPU index is unreachable, take torch from another source:
#   docker compose build --build-arg TORCH_INDEX_URL=https://mirror.example/whl/cpu
#   docker build --build-arg TORCH_SPEC=torch==2.13.0 --build-arg TORCH_INDEX_URL= .  (plain PyPI)
ARG TORCH_SPEC=torch==2.13.0
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN pip install "${TORCH_SPEC}" ${TORCH_INDEX_URL:+--index-url "${TORCH_INDEX_URL}"}

# Every other package at the exact version of the lock (requirements/base.lock, `make lock`),
# then the project itself without resolving anything again, built with the lock's setuptools.
WORKDIR /app
COPY requirements/base.lock ./requirements/
RUN pip install -r requirements/base.lock
COPY pyproject.toml README.md ./
COPY agent_node ./agent_node
COPY bus ./bus
COPY env_server ./env_server
COPY matrpo ./matrpo
COPY run_contract ./run_contract
COPY topology ./topology
RUN pip install --no-build-isolation --no-deps .

# The run directory: docker-compose.yml mounts the `run` volume here.
RUN mkdir -p /matrpo/run
WORKDIR /matrpo
CMD ["python", "-m", "matrpo.launcher", "--help"]
