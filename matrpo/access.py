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

With ``--tls`` the router listens on a ``tls/`` endpoint (default ``tls/0.0.0.0:7447``) and the
clients verify it (``bus.tls``): a fresh CA for this run signs the router's certificate, whose
names are every ``--tls-host``, the ``--listen`` host unless it is a wildcard, localhost,
127.0.0.1 and ::1; the CA's private key is then dropped, never written. Added files:
``router_key.pem`` and ``router_cert.pem`` (the router's, named in ``zenohd.json5``'s
``transport/link/tls``) and ``ca.pem`` (the CA certificate, named in each ``<user>.json`` as
``root_ca_certificate``, relative to the file).

With ``--per-process-dirs`` (docker-compose.yml) the same files go into one subdirectory per
reader, so a container can mount exactly its own: ``router/zenohd.json5``,
``router/passwords.txt`` (and with ``--tls`` the router's key and certificate) for the router,
``<user>/<user>.json`` (and ``<user>/ca.pem``) for each process.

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
from bus.config import router_tls, transport_limits
from bus.tls import (
    CA_FILE,
    DEFAULT_DAYS,
    ROUTER_CERT_FILE,
    ROUTER_KEY_FILE,
    RouterCertificate,
    endpoint_host,
    is_tls,
    is_wildcard,
    issue_router_certificate,
    router_hosts,
    write_ca,
    write_router_files,
)
from run_contract.cli import DefaultsHelpFormatter
from run_contract.config import NAMED_TOPOLOGIES, RunConfig
from run_contract.options import choices
from run_contract.roles import Mode
from topology import run_graph

log = logging.getLogger("matrpo.access")

ZENOHD_FILE = "zenohd.json5"
ROUTER_DIR = "router"
"""With ``--per-process-dirs``: the router's subdirectory (no user is named so)."""


def write_run_access(cfg: RunConfig, directory: Path) -> tuple[Path, Path]:
    """Fresh credentials for every process of ``cfg`` and the embedded router's access file
    (``transport`` + ``access_control`` sections) in ``directory``; (directory, access file)."""
    creds = new_credentials(users(cfg.agents, cfg.mode))
    passwords = write_credentials(directory, creds)
    sections = access_sections(cfg.run_id, run_graph(cfg), cfg.mode, passwords.resolve())
    access = directory / ROUTER_ACCESS_FILE
    access.write_text(json.dumps(sections, indent=2) + "\n")
    return directory.resolve(), access


def zenohd_config(
    cfg: RunConfig, listen: str, dictionary_file: str, tls_dir: str | None = None
) -> dict:
    """A full zenohd router config for the run (the same schema as the Python router's);
    ``tls_dir``: where the router reads its TLS key and certificate (for a ``tls/`` listen)."""
    sections = access_sections(cfg.run_id, run_graph(cfg), cfg.mode, dictionary_file)
    sections["transport"].update(transport_limits())  # message-size cap, no shared memory
    if tls_dir is not None:
        tls = router_tls(f"{tls_dir}/{ROUTER_KEY_FILE}", f"{tls_dir}/{ROUTER_CERT_FILE}")
        sections["transport"]["link"].update(tls["link"])
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        **sections,
    }


def build_parser() -> argparse.ArgumentParser:
    d = RunConfig()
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
        help=f"navigation: number of agents N (default: --config's, else {d.n_agents})",
    )
    p.add_argument(
        "--topology",
        choices=NAMED_TOPOLOGIES,
        default=None,
        help=f"the communication graph (default: --config's, else {d.topology})",
    )
    p.add_argument(
        "--mode",
        choices=choices(Mode),
        default=None,
        help=f"the learner roles (default: --config's, else {d.mode})",
    )
    p.add_argument(
        "--run-id",
        default=None,
        help="the run id, key space matrpo/<run_id>/ (default: --config's; "
        "required without --config)",
    )
    p.add_argument(
        "--listen",
        default=None,
        help="the router's endpoint (default: tcp/0.0.0.0:7447, with --tls tls/0.0.0.0:7447)",
    )
    p.add_argument(
        "--tls",
        action="store_true",
        help="TLS: a per-run CA, the router's key and certificate, and each client's CA file",
    )
    p.add_argument(
        "--tls-host",
        action="append",
        default=[],
        metavar="NAME",
        help="with --tls: a host name or address clients connect to the router by (repeat for "
        "several; required if --listen is a wildcard address; localhost, 127.0.0.1 and ::1 are "
        "always included)",
    )
    p.add_argument(
        "--tls-path",
        default=None,
        help=f"with --tls: the directory where the router reads {ROUTER_KEY_FILE} and "
        f"{ROUTER_CERT_FILE} (default: that of --dictionary-path if given, else the one "
        "written in --out)",
    )
    p.add_argument(
        "--tls-days",
        type=int,
        default=DEFAULT_DAYS,
        help="with --tls: how many days the certificates are valid",
    )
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


def write_per_process(
    out: Path, credentials: dict[str, str], tls: RouterCertificate | None = None
) -> tuple[Path, Path]:
    """The credentials split by reader: ``out/<user>/<user>.json`` for every user (with
    ``tls``: and its own copy of the CA certificate, ``out/<user>/ca.pem``) and the dictionary
    (with ``tls``: and the router's key and certificate) in ``out/router/``; (router
    directory, dictionary file)."""
    out.mkdir(parents=True, exist_ok=True)
    os.chmod(out, 0o700)
    for user, password in credentials.items():
        if tls is not None:
            write_ca(out / user, tls)
        write_user_credentials(out / user, user, password, CA_FILE if tls else None)
    router = out / ROUTER_DIR
    if tls is not None:
        write_router_files(router, tls)
    return router, write_dictionary(router, credentials)


def write_flat(
    out: Path, credentials: dict[str, str], tls: RouterCertificate | None = None
) -> tuple[Path, Path]:
    """Every file in ``out`` (one ``ca.pem`` for all clients); (``out``, dictionary file)."""
    if tls is not None:
        write_ca(out, tls)
        write_router_files(out, tls)
    return out, write_credentials(out, credentials, CA_FILE if tls else None)


def resolve_listen(listen: str | None, tls: bool, tls_hosts: Sequence[str]) -> str:
    """The router's endpoint: ``--listen`` checked against ``--tls`` (a ``tls/`` endpoint
    exactly with it), or the default of either."""
    if listen is None:
        return "tls/0.0.0.0:7447" if tls else "tcp/0.0.0.0:7447"
    if tls and not is_tls(listen):
        raise ValueError(f"--tls: the router must listen on a tls/ endpoint, not {listen}")
    if not tls and is_tls(listen):
        raise ValueError(f"--listen {listen} is TLS: give --tls (the router needs a certificate)")
    if tls and is_wildcard(endpoint_host(listen)) and not tls_hosts:
        router_hosts(listen)  # raises: say which names the certificate must hold
    return listen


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
        if not args.tls and (args.tls_host or args.tls_path):
            raise ValueError("--tls-host and --tls-path need --tls")
        listen = resolve_listen(args.listen, args.tls, args.tls_host)
        graph = run_graph(cfg)
        out: Path = args.out
        creds = new_credentials(users(graph.n_nodes, cfg.mode))
        if ROUTER_DIR in creds:
            raise ValueError(f"a user may not be named {ROUTER_DIR!r}")
        tls = None
        if args.tls:
            hosts = router_hosts(listen, args.tls_host)
            tls = issue_router_certificate(cfg.run_id, hosts, days=args.tls_days)
        write = write_per_process if args.per_process_dirs else write_flat
        router_dir, passwords = write(out, creds, tls)
    except (OSError, ValueError, TypeError) as exc:
        parser.error(str(exc))
    dictionary = args.dictionary_path or str(passwords.resolve())
    tls_dir = None
    if tls is not None:
        default_dir = str(Path(args.dictionary_path).parent) if args.dictionary_path else None
        tls_dir = args.tls_path or default_dir or str(router_dir.resolve())
    text = json.dumps(zenohd_config(cfg, listen, dictionary, tls_dir), indent=2)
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
    if tls is not None:
        log.info("TLS on %s: router certificate for %s, signed by this run's CA (its private "
                 "key is not kept); each client trusts %s", listen, ", ".join(tls.hosts),
                 CA_FILE)  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
