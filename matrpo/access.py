"""``matrpo-access``: credentials and a zenohd router config for one run (docs/security.md).

Writes into ``--out DIR``:

- ``zenohd.json5``: a complete router config for the official ``zenohd`` 1.x (or
  ``python -m bus.router --access``): router mode, ``--listen``, scouting off, user/password
  authentication against ``--dictionary-path`` and the run's default-deny ``access_control``
  policy (``bus.access.access_sections``);
- ``passwords.txt``: the router's ``user:password`` dictionary (mode 0600);
- ``<user>.json`` per process (``env_server``, ``agent_<q>`` or ``central``; mode 0600): what
  ``matrpo-run --connect ENDPOINT --credentials DIR`` hands each process via
  ``$MATRPO_CREDENTIALS``.

With ``--per-process-dirs`` (docker-compose.yml) the same files go into one subdirectory per
reader, so a container can mount exactly its own: ``router/zenohd.json5`` and
``router/passwords.txt`` for the router, ``<user>/<user>.json`` for each process.

Every call makes fresh random passwords. The run is described by ``--config`` (a RunConfig
JSON) or by ``--agents/--topology/--mode/--run-id``; the run id must match the run's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from bus.access import (
    ROUTER_ACCESS_FILE,
    access_sections,
    new_credentials,
    users,
    write_credentials,
    write_dictionary,
    write_user_credentials,
)
from bus.config import transport_limits
from run_contract.cli import DefaultsHelpFormatter
from run_contract.config import RunConfig
from topology import Graph, build

log = logging.getLogger("matrpo.access")

ZENOHD_FILE = "zenohd.json5"
ROUTER_DIR = "router"
"""With ``--per-process-dirs``: the router's subdirectory (no user is named so)."""


def run_graph(cfg: RunConfig) -> Graph:
    """The run's communication graph, built as the agent processes build it."""
    return build(cfg.topology, cfg.agents, cfg.edges or None)


def write_run_access(cfg: RunConfig, directory: Path) -> tuple[Path, Path]:
    """Fresh credentials for every process of ``cfg`` and the embedded router's access file
    (``transport`` + ``access_control`` sections) in ``directory``; (directory, access file)."""
    creds = new_credentials(users(cfg.agents, cfg.mode))
    passwords = write_credentials(directory, creds)
    sections = access_sections(cfg.run_id, run_graph(cfg), cfg.mode, passwords.resolve())
    access = directory / ROUTER_ACCESS_FILE
    access.write_text(json.dumps(sections, indent=2) + "\n")
    return directory.resolve(), access


def zenohd_config(cfg: RunConfig, listen: str, dictionary_file: str) -> dict:
    """A full zenohd router config for the run (the same schema as the Python router's)."""
    sections = access_sections(cfg.run_id, run_graph(cfg), cfg.mode, dictionary_file)
    sections["transport"].update(transport_limits())  # message-size cap, no shared memory
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        **sections,
    }


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="matrpo-access",
        description="Write per-process credentials and a zenohd.json5 (user/password "
        "authentication + access policy from the topology) for one run.",
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--out", type=Path, required=True, help="output directory (made 0700)")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="the run's RunConfig JSON (default: none: RunConfig's defaults and the flags below)",
    )
    p.add_argument(
        "--agents",
        type=int,
        default=None,
        help="navigation: number of agents N (default: --config's, else 3)",
    )
    p.add_argument(
        "--topology",
        default=None,
        help="ring, line, star or complete (default: --config's, else ring)",
    )
    p.add_argument(
        "--mode",
        default=None,
        help="matrpo, independent or centralized (default: --config's, else matrpo)",
    )
    p.add_argument(
        "--run-id",
        default=None,
        help="the run id, key space matrpo/<run_id>/ (default: --config's; "
        "required without --config)",
    )
    p.add_argument("--listen", default="tcp/0.0.0.0:7447", help="the router's endpoint")
    p.add_argument(
        "--dictionary-path",
        default=None,
        help="where the router reads passwords.txt (e.g. its path inside the container; "
        "default: the one in --out)",
    )
    p.add_argument(
        "--per-process-dirs",
        action="store_true",
        help=f"write {ROUTER_DIR}/{ZENOHD_FILE}, {ROUTER_DIR}/passwords.txt and "
        "<user>/<user>.json (one directory per reader, each 0700) instead of one flat directory",
    )
    return p


def write_per_process(out: Path, credentials: dict[str, str]) -> tuple[Path, Path]:
    """The credentials split by reader: ``out/<user>/<user>.json`` for every user and the
    dictionary in ``out/router/``; (router directory, dictionary file)."""
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    for user, password in credentials.items():
        write_user_credentials(out / user, user, password)
    router = out / ROUTER_DIR
    return router, write_dictionary(router, credentials)


def main(argv: Sequence[str] | None = None) -> int:
    """The ``matrpo-access`` console entry point."""
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level="INFO", format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        cfg = RunConfig.load(args.config) if args.config else RunConfig()
        top = {
            "n_agents": args.agents,
            "topology": args.topology,
            "mode": args.mode,
            "run_id": args.run_id,
        }
        cfg = dataclasses.replace(cfg, **{k: v for k, v in top.items() if v is not None})
        if not args.config and args.run_id is None:
            parser.error("give --run-id (or --config)")
        graph = run_graph(cfg)
        out: Path = args.out
        creds = new_credentials(users(graph.n_nodes, cfg.mode))
        if ROUTER_DIR in creds:
            raise ValueError(f"a user may not be named {ROUTER_DIR!r}")
        if args.per_process_dirs:
            router_dir, passwords = write_per_process(out, creds)
        else:
            router_dir, passwords = out, write_credentials(out, creds)
    except (OSError, ValueError, TypeError) as exc:
        parser.error(str(exc))
    dictionary = args.dictionary_path or str(passwords.resolve())
    text = json.dumps(zenohd_config(cfg, args.listen, dictionary), indent=2)
    header = (
        f"// zenohd config for run {cfg.run_id!r}: {cfg.agents} agents, topology "
        f"{cfg.topology}, mode {cfg.mode}. Generated by matrpo-access; default-deny policy.\n"
    )
    (router_dir / ZENOHD_FILE).write_text(header + text + "\n")
    log.info(
        "wrote %s, %s and %d credentials files to %s",
        ZENOHD_FILE,
        passwords.name,
        len(users(graph.n_nodes, cfg.mode)),
        out,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
