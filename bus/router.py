"""A standalone Zenoh router: a Python session in ``router`` mode that routes for clients.

Run it as ``python -m bus.router --listen tcp/127.0.0.1:7447`` (console script entry point
``bus.router:main``). It serves until SIGTERM or SIGINT, then closes and exits 0.

It accepts the subset of ``zenohd``'s flags that docker-compose.yml gives the ``zenohd``
service (``-c/--config FILE``, ``-l/--listen ENDPOINT``, ``--no-multicast-scouting``), so the
same command line and the same mounted JSON5 file run either router (tests/deploy).

``--access FILE`` takes the ``transport/auth/usrpwd`` and ``access_control`` sections of a
zenoh JSON5 config (e.g. the launcher's ``router_access.json5`` or a ``zenohd.json5`` written
by ``matrpo-access``): clients must then authenticate and only reach the keys granted to them.
A ``--config FILE`` with those sections (``matrpo-access``'s ``zenohd.json5``, as
docker-compose.yml gives zenohd) enforces them just the same. A ``tls/`` listen endpoint needs
the router's key and certificate in ``transport/link/tls`` of either file (``matrpo-access
--tls``); without them the router refuses to start, with an error naming the keys.

Whatever the config file says, the router drops any message larger than
``bus.config.ZENOH_MAX_MESSAGE_SIZE`` (as every client of ``bus.config`` does), and zenoh's own
log (``RUST_LOG``) never prints a config (``bus.config.init_zenoh_log``).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from bus.config import DEFAULT_ENDPOINT, ZENOH_MAX_MESSAGE_SIZE, init_zenoh_log, router_config
from run_contract.cli import DefaultsHelpFormatter
from run_contract.plumbing import ExitCode, StopFlag, on_stop_signals, setup_logging

log = logging.getLogger("bus.router")


def run_router(
    listen: str | None,
    stop_event: threading.Event,
    *,
    extra: dict | None = None,
    ready: threading.Event | None = None,
    file: str | Path | None = None,
) -> None:
    """Serve a router session on ``listen`` until ``stop_event`` is set.

    ``extra`` is merged into the router config (e.g. access control); ``file`` is a zenohd
    JSON5 config to start from (``listen`` None keeps its endpoints); ``ready`` is set once
    the router listens. Raises ``zenoh.ZError`` if the endpoint cannot be opened.
    """
    session = zenoh.open(router_config(listen, extra=extra, file=file))
    listen = listen or f"the endpoints of {file}"
    try:
        log.info("zenoh router %s listening on %s (messages up to %d B)", session.zid(), listen,
                 ZENOH_MAX_MESSAGE_SIZE)  # fmt: skip
        if ready is not None:
            ready.set()
        stop_event.wait()
        log.info("zenoh router on %s stopping", listen)
    finally:
        session.close()


def _parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="bus.router",
        description=__doc__.splitlines()[0],
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument(
        "-l",
        "--listen",
        default=None,
        help=f"zenoh endpoint to listen on (default: the --config file's, else {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "-c",
        "--config",
        type=Path,
        default=None,
        help="a zenohd JSON5 config file to start from (default: none)",
    )
    p.add_argument(
        "--no-multicast-scouting",
        action="store_true",
        help="accepted for zenohd compatibility; multicast scouting is always off here",
    )
    p.add_argument(
        "--access",
        default=None,
        help="zenoh JSON5 config whose transport/auth/usrpwd and access_control sections "
        "this router enforces (default: none, open router)",
    )
    p.add_argument("--log-level", default="INFO", help="python log level")
    return p.parse_args(argv)


def access_extra(path: str) -> dict:
    """The ``transport/auth/usrpwd``, ``transport/link/tls`` (the router's TLS key and
    certificate) and ``access_control`` sections of the config at ``path`` (parsed and
    validated by zenoh itself, so JSON5 with comments works)."""
    cfg = zenoh.Config.from_file(path)

    def section(key: str) -> dict:
        return {k: v for k, v in json.loads(cfg.get_json(key)).items() if v is not None}

    extra: dict = {"access_control": json.loads(cfg.get_json("access_control"))}
    usrpwd, tls = section("transport/auth/usrpwd"), section("transport/link/tls")
    if usrpwd:
        extra.setdefault("transport", {})["auth"] = {"usrpwd": usrpwd}
    if tls:
        extra.setdefault("transport", {})["link"] = {"tls": tls}
    return extra


def main(argv: Sequence[str] | None = None) -> int:
    """Console entry point: run the router until SIGTERM/SIGINT; 0 on a clean stop."""
    args = _parse(argv)
    if args.listen is None and args.config is None:
        args.listen = DEFAULT_ENDPOINT
    setup_logging(args.log_level)
    init_zenoh_log()  # RUST_LOG, with the targets that print configs held at info
    try:
        extra = access_extra(args.access) if args.access else None
    except (zenoh.ZError, OSError, ValueError) as exc:
        log.error("cannot load access config %s: %s", args.access, exc)
        return ExitCode.FAILURE
    # what the router will enforce: --access on top of the --config file (as zenohd reads
    # transport/auth/usrpwd and access_control from its config file)
    try:
        enforced = extra or (access_extra(str(args.config)) if args.config else None)
    except (zenoh.ZError, OSError, ValueError) as exc:
        log.error("cannot load config %s: %s", args.config, exc)
        return ExitCode.FAILURE
    if enforced:
        acl = enforced["access_control"]
        auth = "on" if "auth" in enforced.get("transport", {}) else "off"
        log.info("access control %s (default %s, %d rules); authentication %s",
                 "on" if acl.get("enabled") else "off", acl.get("default_permission"),
                 len(acl.get("rules") or []), auth)  # fmt: skip
    stop = StopFlag()
    on_stop_signals(stop)
    # stop.wait() in the main thread would block signal delivery in a C call on some
    # platforms; run the router in a thread and wake up periodically instead.
    errors: list[BaseException] = []

    def serve() -> None:
        try:
            run_router(args.listen, stop.event, extra=extra, file=args.config)
        except BaseException as exc:  # reported below, the thread must not die silently
            errors.append(exc)
            stop.set()

    worker = threading.Thread(target=serve, name="zenoh-router", daemon=True)
    worker.start()
    while not stop.wait(0.2):
        pass
    if stop.signum:
        log.info("received %s", signal.Signals(stop.signum).name)
    worker.join(timeout=10)
    if errors:
        log.error("router on %s failed: %s", args.listen or args.config, errors[0])
        return ExitCode.FAILURE
    if worker.is_alive():
        log.error("router on %s did not stop within 10 s", args.listen or args.config)
        return ExitCode.FAILURE
    return ExitCode.OK


if __name__ == "__main__":
    sys.exit(main())
