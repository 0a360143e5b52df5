"""A small wrapper around one Zenoh session: reliable blocking puts, queued subscriptions and
liveliness tokens.

Pitfalls handled here (each met when the bus was built, and checked in tests/bus/):

- a session inherited over ``fork()`` silently delivers nothing: open the :class:`Bus` in the
  process that uses it (after start); using it from a forked child raises ``RuntimeError``;
- a session with callback subscribers that is not closed hangs the interpreter at exit: use
  ``with Bus(...) as bus:`` (or call :meth:`Bus.close`);
- ``CongestionControl.DROP`` (zenoh's default) loses bursts through a router: every publisher
  here is declared with ``CongestionControl.BLOCK`` and ``Reliability.RELIABLE``;
- a put before the subscriber is declared is lost: declare subscriptions first, then wait for
  the peers' liveliness tokens (:meth:`Bus.wait_for_tokens`) before the first put.

Limits on what a peer can make this process hold (docs/security.md): zenoh drops a message
larger than ``bus.config.ZENOH_MAX_MESSAGE_SIZE`` (and :meth:`Bus.put` refuses to send a payload
above ``MAX_MESSAGE_BYTES``); each subscription queues at most :data:`MAX_QUEUED_SAMPLES`
samples and :data:`MAX_QUEUED_BYTES` bytes, and drops (counted as ``overflow`` in
:attr:`Bus.drops`, with the key) what arrives beyond, without blocking zenoh's callback thread.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator

import zenoh

from bus.access import credentials_from_env
from bus.config import MAX_MESSAGE_BYTES, client_config, init_zenoh_log
from bus.schemas import OVERFLOW, DropCounter

log = logging.getLogger("bus")

TokenCallback = Callable[[str, bool], None]

MAX_QUEUED_SAMPLES = 4096
"""Samples one subscription queues before it drops: over 3x the largest legitimate burst, the
env server's N * C actions of one step on ``agent/*/action`` (N = 12 agents, C <= B = 100
chunks: 1,200); an agent's subscriptions hold at most C observations of one step, one link
message per activation and neighbour, and a few scale / control messages."""
MAX_QUEUED_BYTES = 64 * 1024 * 1024
"""Bytes one subscription queues before it drops: 16 messages of the largest size
(MAX_MESSAGE_BYTES); legitimately a queue holds one step's observations (B rows) or a few
LinkMsgs (480 KB at the paper's largest size)."""


class _SampleQueue:
    """A FIFO of ``(key, payload)`` bounded in samples and bytes; :meth:`offer` never blocks."""

    def __init__(self, max_samples: int, max_bytes: int) -> None:
        self.max_samples = max_samples
        self.max_bytes = max_bytes
        self._items: deque[tuple[str, bytes]] = deque()
        self._bytes = 0
        self._cond = threading.Condition()

    def offer(self, key: str, size: int, payload: Callable[[], bytes]) -> bool:
        """Append ``(key, payload())`` if ``size`` more bytes fit; else False, and ``payload``
        (the copy out of zenoh's buffer) is never called."""
        with self._cond:
            if len(self._items) >= self.max_samples or self._bytes + size > self.max_bytes:
                return False
            self._items.append((key, payload()))
            self._bytes += size
            self._cond.notify()
        return True

    def get(self, timeout: float | None) -> tuple[str, bytes] | None:
        """The oldest item, waiting up to ``timeout`` s (None: forever, <= 0: poll)."""
        with self._cond:
            if timeout is not None and timeout <= 0:
                ok = bool(self._items)
            else:
                ok = self._cond.wait_for(lambda: bool(self._items), timeout=timeout)
            if not ok:
                return None
            item = self._items.popleft()
            self._bytes -= len(item[1])
            return item

    def qsize(self) -> int:
        with self._cond:
            return len(self._items)


class ConnectError(RuntimeError):
    """A run process could not open its session to the router (`Bus.connect_process`)."""


class Bus:
    """One Zenoh session (context manager).

    >>> with Bus(client_config("tcp/127.0.0.1:7447")) as bus:   # doctest: +SKIP
    ...     bus.subscribe("matrpo/run/env/obs/0")
    ...     bus.put("matrpo/run/agent/0/action", payload)
    ...     got = bus.recv("matrpo/run/env/obs/0", timeout=1.0)
    """

    def __init__(
        self,
        config: zenoh.Config,
        name: str = "bus",
        *,
        drops: DropCounter | None = None,
        max_queued: int = MAX_QUEUED_SAMPLES,
        max_queued_bytes: int = MAX_QUEUED_BYTES,
    ) -> None:
        self.name = name
        self.drops = drops if drops is not None else DropCounter(name)
        """Where samples a full subscription queue drops are counted (reason ``overflow``);
        pass the process's own DropCounter to have them in its ``drops`` metric."""
        self.max_queued = max_queued
        self.max_queued_bytes = max_queued_bytes
        self._config = config
        self._session: zenoh.Session | None = None
        self._pid: int | None = None
        self._lock = threading.Lock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._queues: dict[str, _SampleQueue] = {}
        self._subscribers: list[zenoh.Subscriber] = []
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._tracked: set[str] = set()
        self._live: dict[str, bool] = {}
        self._live_cond = threading.Condition()

    @classmethod
    def connect_process(
        cls,
        connect: str,
        name: str,
        drops: DropCounter,
        retry_s: float,
        stopped: Callable[[], bool] | None = None,
    ) -> Bus:
        """The open client session of run process ``name`` (the env server, a learner) to the
        router at ``connect``, with its credentials from ``$MATRPO_CREDENTIALS`` (if set),
        retrying for ``retry_s`` while the router comes up (or until ``stopped()``).
        ConnectError naming the endpoint and why: a bad credentials file, a tls/ endpoint
        without its CA, no router."""
        try:
            return cls.client(connect, name=name, drops=drops, **credentials_from_env()).open(
                retry_s=retry_s, stopped=stopped
            )
        except (ValueError, OSError, zenoh.ZError) as exc:
            raise ConnectError(f"cannot connect to {connect}: {exc}") from exc

    @classmethod
    def client(
        cls, connect: str, name: str = "bus", *, drops: DropCounter | None = None, **auth: str
    ) -> Bus:
        """A (not yet open) client bus connecting to the router at ``connect``."""
        return cls(client_config(connect, **auth), name=name, drops=drops)

    # ------------------------------------------------------------------ lifecycle

    def open(self, retry_s: float = 0.0, stopped: Callable[[], bool] | None = None) -> Bus:
        """Open the session in the calling process.

        A client whose router is not (yet) reachable fails at once with ``zenoh.ZError``;
        ``retry_s`` keeps retrying for that many seconds (for processes started together with
        the router) before re-raising the last error, or sooner once ``stopped()`` is true
        (a process asked to stop meanwhile).
        """
        if self._session is not None:
            raise RuntimeError(f"{self.name}: session already open")
        init_zenoh_log()  # RUST_LOG, never at a level that prints this config's password
        deadline = time.monotonic() + retry_s
        while True:
            try:
                self._session = zenoh.open(self._config)
                break
            except zenoh.ZError as exc:
                if time.monotonic() >= deadline or (stopped is not None and stopped()):
                    raise
                log.debug("%s: open failed (%s), retrying", self.name, exc)
                time.sleep(0.1)
        self._pid = os.getpid()
        log.debug("%s: session %s open", self.name, self._session.zid())
        return self

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent)."""
        session, self._session = self._session, None
        if session is None:
            return
        if self._pid != os.getpid():  # a forked copy must not touch the parent's session
            return
        for token in self._tokens.values():
            _quietly(token.undeclare)
        for sub in self._subscribers:
            _quietly(sub.undeclare)
        for pub in self._publishers.values():
            _quietly(pub.undeclare)
        self._tokens.clear()
        self._subscribers.clear()
        self._publishers.clear()
        self._tracked.clear()
        self._live.clear()
        _quietly(session.close)
        self.drops.flush()
        log.debug("%s: session closed", self.name)

    def __enter__(self) -> Bus:
        return self.open() if self._session is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def session(self) -> zenoh.Session:
        """The open zenoh session (raises if closed or inherited over fork)."""
        if self._session is None:
            raise RuntimeError(f"{self.name}: session is not open")
        if self._pid != os.getpid():
            raise RuntimeError(
                f"{self.name}: session was opened in process {self._pid}, not this one "
                "(a session inherited over fork delivers nothing; open it after start)"
            )
        return self._session

    @property
    def is_open(self) -> bool:
        return self._session is not None

    # ------------------------------------------------------------------ publish

    def publisher(self, key: str) -> zenoh.Publisher:
        """The (cached) reliable, blocking publisher for ``key``."""
        with self._lock:
            pub = self._publishers.get(key)
            if pub is None:
                pub = self.session.declare_publisher(
                    key,
                    congestion_control=zenoh.CongestionControl.BLOCK,
                    reliability=zenoh.Reliability.RELIABLE,
                )
                self._publishers[key] = pub
            return pub

    def put(self, key: str, payload: bytes) -> None:
        """Publish ``payload`` on ``key`` (blocks rather than drops under congestion).

        Raises ValueError for a payload above ``bus.config.MAX_MESSAGE_BYTES``, which every
        receiver would drop silently.
        """
        if len(payload) > MAX_MESSAGE_BYTES:
            raise ValueError(
                f"{self.name}: {len(payload)} B on {key!r} is more than the bus carries "
                f"(MAX_MESSAGE_BYTES = {MAX_MESSAGE_BYTES})"
            )
        self.publisher(key).put(payload)

    # ------------------------------------------------------------------ subscribe

    def subscribe(self, key_expr: str) -> None:
        """Subscribe to ``key_expr``; samples queue up for :meth:`recv` with the same string.

        The queue is bounded (``max_queued`` samples, ``max_queued_bytes`` bytes): a sample
        arriving at a full queue is dropped and counted in :attr:`drops` (``overflow``).
        """
        with self._lock:
            if key_expr in self._queues:
                return
            q = _SampleQueue(self.max_queued, self.max_queued_bytes)
            drops, limit = self.drops, f"{self.max_queued} samples / {self.max_queued_bytes} B"

            def on_sample(sample: zenoh.Sample) -> None:  # on zenoh's thread: never block
                key = str(sample.key_expr)
                if not q.offer(key, len(sample.payload), sample.payload.to_bytes):
                    drops.count(OVERFLOW, key, f"{OVERFLOW}: queue of {key_expr!r} full ({limit})")

            sub = self.session.declare_subscriber(key_expr, on_sample)
            self._queues[key_expr] = q
            self._subscribers.append(sub)

    def recv(self, key_expr: str, timeout: float | None = None) -> tuple[str, bytes] | None:
        """The next ``(key, payload)`` of subscription ``key_expr``, or None after ``timeout``.

        ``timeout=None`` waits forever; ``0`` polls.
        """
        q = self._queues.get(key_expr)
        if q is None:
            raise KeyError(f"{self.name}: not subscribed to {key_expr!r}")
        return q.get(timeout)

    def messages(
        self,
        key_expr: str,
        timeout: float,
        *,
        check: Callable[[], None],
        timed_out: Callable[[], Exception],
        poll_s: float,
    ) -> Iterator[tuple[str, bytes]]:
        """Every ``(key, payload)`` arriving on subscription ``key_expr`` for ``timeout``
        seconds, for a caller that stops iterating once it has what it waited for.

        Before each wait of at most ``poll_s`` it calls ``check``, which raises to abandon the
        wait (a peer failed, a stop signal); at the deadline it raises ``timed_out()``.
        """
        deadline = time.monotonic() + timeout
        while True:
            check()
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise timed_out()
            item = self.recv(key_expr, timeout=min(poll_s, remaining))
            if item is not None:
                yield item

    def pending(self, key_expr: str) -> int:
        """Number of samples queued on subscription ``key_expr``."""
        return self._queues[key_expr].qsize()

    # ------------------------------------------------------------------ liveliness

    def declare_token(self, key: str) -> zenoh.LivelinessToken:
        """Declare a liveliness token on ``key`` (alive until :meth:`close` or process death)."""
        with self._lock:
            if key not in self._tokens:
                self._tokens[key] = self.session.liveliness().declare_token(key)
            return self._tokens[key]

    def undeclare_token(self, key: str) -> None:
        """Withdraw the token on ``key`` (peers see it lost)."""
        with self._lock:
            token = self._tokens.pop(key, None)
        if token is not None:
            token.undeclare()

    def alive(self, key_expr: str, timeout: float = 1.0) -> set[str]:
        """Keys of the liveliness tokens matching ``key_expr`` now (one ``liveliness().get``).

        Caveat (measured, zenoh 1.10.2, client mode): once this session also holds a liveliness
        *subscriber*, a get occasionally (~3 %) answers empty although the token exists. Use
        :meth:`wait_for_tokens` / :meth:`watch_tokens` (subscriber based) for decisions.
        """
        replies = self.session.liveliness().get(key_expr, timeout=timeout)
        keys: set[str] = set()
        for reply in replies:
            if reply.ok is not None:
                keys.add(str(reply.ok.key_expr))
        return keys

    def wait_for_tokens(self, keys: Iterable[str], timeout: float) -> bool:
        """True once every token in ``keys`` (exact keys, no wildcards) is alive; False if
        ``timeout`` seconds pass first (the missing ones are logged).

        Tracked with a liveliness subscriber per key (history on), not by polling ``get``.
        """
        wanted = set(keys)
        for key in wanted:
            if any(c in key for c in "*$"):
                raise ValueError(f"wait_for_tokens needs exact keys, got {key!r}")
            self._track(key)
        with self._live_cond:
            ok = self._live_cond.wait_for(
                lambda: all(self._live.get(k, False) for k in wanted), timeout=timeout
            )
            missing = sorted(k for k in wanted if not self._live.get(k, False))
        if not ok:
            log.warning("%s: liveliness tokens still missing: %s", self.name, missing)
        return ok

    def _track(self, key: str) -> None:
        """Follow token ``key`` into ``self._live`` (once per key)."""
        with self._lock:
            if key in self._tracked:
                return
            self._tracked.add(key)

            def on_sample(sample: zenoh.Sample) -> None:
                alive = sample.kind == zenoh.SampleKind.PUT
                with self._live_cond:
                    self._live[str(sample.key_expr)] = alive
                    self._live_cond.notify_all()

            sub = self.session.liveliness().declare_subscriber(key, on_sample, history=True)
            self._subscribers.append(sub)

    def watch_tokens(self, key_expr: str, callback: TokenCallback, history: bool = True) -> None:
        """Call ``callback(key, alive)`` whenever a token matching ``key_expr`` appears
        (``alive=True``) or is lost (``alive=False``: undeclared, session closed, process died).

        With ``history`` the tokens already present are reported first. Only changes are
        reported: zenoh may deliver the same token twice (history and live declaration, cf.
        eclipse-zenoh/zenoh#2523), so repeats are filtered per key. The callback runs on a zenoh
        thread: keep it short (e.g. set an Event or push to a queue); exceptions are logged.
        """
        state: dict[str, bool] = {}
        state_lock = threading.Lock()

        def on_sample(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            alive = sample.kind == zenoh.SampleKind.PUT
            with state_lock:
                if state.get(key, False) == alive:
                    return
                state[key] = alive
            try:
                callback(key, alive)
            except Exception:  # a buggy callback must not kill the zenoh thread
                log.exception("%s: liveliness callback failed for %s", self.name, key)

        sub = self.session.liveliness().declare_subscriber(key_expr, on_sample, history=history)
        with self._lock:
            self._subscribers.append(sub)


def _quietly(fn: Callable[[], object]) -> None:
    try:
        fn()
    except Exception as exc:  # closing must never raise
        log.debug("ignored error while closing: %s", exc)
