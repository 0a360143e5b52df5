# A MATRPO run as containers: a zenohd router, two one-shot steps (`config`, `access`), the env
# server and N = 3 agents (one image, built from ./Dockerfile). Every client reaches the router
# through its explicit endpoint tcp/zenohd:7447; multicast scouting is off everywhere. The
# router authenticates every process (user/password) and enforces the run's default-deny
# access policy; the `access` step generates both, with fresh passwords, into the volume
# `access`, of which each container mounts only its own directory (docs/deployment.md; needs
# Docker Compose >= 2.26 for `volume: subpath`). The same holds for the run
# volume `run`: the `config` step writes public/config.json and one private folder (0700) per
# process; the env server and each agent mount only their own folder (read-write) and public/
# (read-only), so no container can read another's policy, critic, rewards or returns.
#
#   docker compose up --build --detach    # build, then start the stack in the background
#   docker compose wait env_server        # block until training ends; exits with its code
#   docker compose logs env_server        # its log (add -f to follow; any service by name)
#   docker compose down -v                # remove containers and volumes
# (Compose >= 2.26.) Not `up --exit-code-from env_server` without naming services: it implies
# --abort-on-container-exit, so the one-shot `config` exiting 0 tears the stack down.
#
# Variables (shell or .env): MATRPO_ITERATIONS, MATRPO_EPISODES, MATRPO_STEPS,
# MATRPO_ADMM_ACTIVATIONS, MATRPO_SEED, MATRPO_AGENTS (must equal the number of agent_<q>
# services), MATRPO_TOPOLOGY, MATRPO_RUN_ID, ZENOH_PUBLISH (host address:port the router is
# published on). Outputs on the host: docs/deployment.md (a bind-backed `run` volume).
# Adding an agent: see docs/deployment.md, "A fourth agent".
# tests/deploy/test_compose.py runs each service's command below as a local process.

x-matrpo: &matrpo
  image: matrpo-bus:local
  build:
    context: .
    dockerfile: Dockerfile
  environment: &environment
    PYTHONUNBUFFERED: "1"
    # one torch thread per process: N + 1 processes share the host's cores
    OMP_NUM_THREADS: "1"

# The services that join the run wait for the two one-shot steps and for the router container;
# their zenoh sessions retry the router for start_timeout_s (RunConfig) while it comes up.
x-client: &client
  <<: *matrpo
  depends_on:
    config:
      condition: service_completed_successfully
    access:
      condition: service_completed_successfully
    zenohd:
      condition: service_started

services:
  zenohd:
    image: eclipse/zenoh:1.10.2 # the router, same release as the eclipse-zenoh Python package
    init: true
    command:
      - --config
      - /matrpo/access/router/zenohd.json5
      - --listen
      - tcp/0.0.0.0:7447
      - --no-multicast-scouting
    depends_on:
      access:
        condition: service_completed_successfully
    volumes:
      # the generated config (usrpwd + access_control) and the passwords it names; the router
      # sees these two files only, at the very path the access step wrote them to
      - type: volume
        source: access
        target: /matrpo/access/router
        read_only: true
        volume: { subpath: router }
    environment:
      RUST_LOG: ${RUST_LOG:-info}
    ports:
      # only for processes outside this compose project (other hosts, a monitor)
      - ${ZENOH_PUBLISH:-127.0.0.1:7447}:7447

  # Resolves the run configuration once and writes it to public/config.json of the run volume
  # for every process, and creates each process's private folder (env_server/, agent_<q>/).
  config:
    <<: *matrpo
    volumes:
      - run:/matrpo/run
    command:
      - python
      - -m
      - matrpo.launcher
      - --write-config
      - /matrpo/run/public/config.json
      - --run-dir
      - /matrpo/run
      - --run-id
      - ${MATRPO_RUN_ID:-compose}
      - --task
      - navigation
      - --agents
      - ${MATRPO_AGENTS:-3}
      - --topology
      - ${MATRPO_TOPOLOGY:-ring}
      - --iterations
      - ${MATRPO_ITERATIONS:-20}
      - --episodes
      - ${MATRPO_EPISODES:-20}
      - --steps
      - ${MATRPO_STEPS:-100}
      - --admm-activations
      - ${MATRPO_ADMM_ACTIVATIONS:-30}
      - --seed
      - ${MATRPO_SEED:-0}

  # Fresh credentials for this run and the router's config (authentication + the access policy
  # of the run's topology, from config.json), one directory per reader in the volume `access`:
  # router/{zenohd.json5,passwords.txt} and <user>/<user>.json. No secret is in the repository.
  access:
    <<: *matrpo
    depends_on:
      config:
        condition: service_completed_successfully
    command: [python, -m, matrpo.access, --config, /matrpo/public/config.json,
              --out, /matrpo/access, --per-process-dirs,
              --dictionary-path, /matrpo/access/router/passwords.txt]
    volumes:
      - &public # the run's config.json, read-only (it holds no private data)
        type: volume
        source: run
        target: /matrpo/public
        read_only: true
        volume: { subpath: public }
      - access:/matrpo/access

  env_server:
    <<: *client
    command: [python, -m, env_server.server, --config, /matrpo/public/config.json,
              --run-dir, /matrpo/run, --connect, tcp/zenohd:7447]
    volumes:
      - *public
      # its own folder only: returns.jsonl (every agent's return) stays in this container
      - type: volume
        source: run
        target: /matrpo/run/env_server
        volume: { subpath: env_server }
      - type: volume
        source: access
        target: /matrpo/access/env_server
        read_only: true
        volume: { subpath: env_server }
    environment:
      <<: *environment
      MATRPO_CREDENTIALS: /matrpo/access/env_server/env_server.json

  agent_0:
    <<: *client
    command: [python, -m, agent_node.process, --id, "0", --config, /matrpo/public/config.json,
              --run-dir, /matrpo/run, --connect, tcp/zenohd:7447]
    volumes:
      - *public
      - type: volume # its own folder only: checkpoints and metrics
        source: run
        target: /matrpo/run/agent_0
        volume: { subpath: agent_0 }
      - type: volume
        source: access
        target: /matrpo/access/agent_0
        read_only: true
        volume: { subpath: agent_0 }
    environment:
      <<: *environment
      MATRPO_CREDENTIALS: /matrpo/access/agent_0/agent_0.json

  agent_1:
    <<: *client
    command: [python, -m, agent_node.process, --id, "1", --config, /matrpo/public/config.json,
              --run-dir, /matrpo/run, --connect, tcp/zenohd:7447]
    volumes:
      - *public
      - type: volume # its own folder only: checkpoints and metrics
        source: run
        target: /matrpo/run/agent_1
        volume: { subpath: agent_1 }
      - type: volume
        source: access
        target: /matrpo/access/agent_1
        read_only: true
        volume: { subpath: agent_1 }
    environment:
      <<: *environment
      MATRPO_CREDENTIALS: /matrpo/access/agent_1/agent_1.json

  agent_2:
    <<: *client
    command: [python, -m, agent_node.process, --id, "2", --config, /matrpo/public/config.json,
              --run-dir, /matrpo/run, --connect, tcp/zenohd:7447]
    volumes:
      - *public
      - type: volume # its own folder only: checkpoints and metrics
        source: run
        target: /matrpo/run/agent_2
        volume: { subpath: agent_2 }
      - type: volume
        source: access
        target: /matrpo/access/agent_2
        read_only: true
        volume: { subpath: agent_2 }
    environment:
      <<: *environment
      MATRPO_CREDENTIALS: /matrpo/access/agent_2/agent_2.json

volumes:
  run: {} # config: public/config.json; env_server/, agent_<q>/: one private folder per process
  access: {} # credentials: `docker compose down -v` removes them with the run
