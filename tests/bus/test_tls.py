"""TLS between the router and its clients (issue 16, item 5): the per-run CA and router
certificate of ``bus.tls``, the zenoh configs of ``bus.config``, the files of ``matrpo-access
--tls``, and a real router process on ``tls/127.0.0.1`` that only this run's clients reach."""

from __future__ import annotations

import contextlib
import json
import socket
import stat
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from bus_procs import kill, spawn, start_router
from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from bus import Bus, client_config, obs_key, router_config
from bus.access import load_credentials, users
from bus.config import router_tls
from bus.tls import (
    CA_FILE,
    ROUTER_CERT_FILE,
    ROUTER_KEY_FILE,
    endpoint_host,
    issue_router_certificate,
    router_hosts,
    subject_name,
    write_ca,
    write_router_files,
)
from tests.procs import deliver, free_port, port_open, wait_until

RUN = "tls"
MARKER = b"eavesdrop-me-0123456789abcdef"


def _verify(ca_pem: bytes, cert_pem: bytes) -> None:
    """Raise unless ``cert_pem`` is signed by the key of ``ca_pem``."""
    ca = x509.load_pem_x509_certificate(ca_pem)
    cert = x509.load_pem_x509_certificate(cert_pem)
    ca.public_key().verify(
        cert.signature, cert.tbs_certificate_bytes, ec.ECDSA(cert.signature_hash_algorithm)
    )


# ---------------------------------------------------------------------- certificates (pure)


def test_router_certificate_is_signed_by_a_fresh_ca_and_names_the_hosts():
    hosts = router_hosts("tls/0.0.0.0:7447", ["zenohd", "10.213.77.1"])
    assert hosts == ["zenohd", "10.213.77.1", "localhost", "127.0.0.1", "::1"]
    one = issue_router_certificate(RUN, hosts)
    other = issue_router_certificate(RUN, hosts)
    _verify(one.ca_pem, one.cert_pem)
    with pytest.raises(Exception):  # noqa: B017 - cryptography's InvalidSignature
        _verify(other.ca_pem, one.cert_pem)  # another run's CA did not sign it
    ca = x509.load_pem_x509_certificate(one.ca_pem)
    cert = x509.load_pem_x509_certificate(one.cert_pem)
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert san.get_values_for_type(x509.DNSName) == ["zenohd", "localhost"]
    assert [str(a) for a in san.get_values_for_type(x509.IPAddress)] == [
        "10.213.77.1", "127.0.0.1", "::1"
    ]  # fmt: skip
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)
    assert ca.public_key().curve.name == "secp256r1"
    # the key is the certificate's (PKCS#8), not the CA's
    key = serialization.load_pem_private_key(one.key_pem, password=None)
    assert one.key_pem.startswith(b"-----BEGIN PRIVATE KEY-----")
    pub = serialization.PublicFormat.SubjectPublicKeyInfo
    der = serialization.Encoding.DER
    assert key.public_key().public_bytes(der, pub) == cert.public_key().public_bytes(der, pub)
    assert key.public_key().public_bytes(der, pub) != ca.public_key().public_bytes(der, pub)


def test_router_hosts_and_names_are_checked():
    assert router_hosts("tls/10.0.0.5:7447") == ["10.0.0.5", "localhost", "127.0.0.1", "::1"]
    assert router_hosts("tls/[::1]:7447", ["LOCALHOST"]) == ["LOCALHOST", "::1", "127.0.0.1"]
    assert endpoint_host("tls/[fe80::1]:7447#iface=eth0") == "fe80::1"
    with pytest.raises(ValueError, match="every interface"):
        router_hosts("tls/0.0.0.0:7447")
    with pytest.raises(ValueError, match="no underscores"):
        subject_name("env_server")
    with pytest.raises(ValueError, match="wildcard"):
        subject_name("::")
    with pytest.raises(ValueError, match="PROTO/HOST:PORT"):
        endpoint_host("tls/nohost")
    for days in (0, 3651, 100_000_000):
        with pytest.raises(ValueError, match="1 to 3650 days"):
            issue_router_certificate(RUN, ["localhost"], days=days)


# ---------------------------------------------------------------------- zenoh configs


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> dict[str, Path]:
    """This run's router files and CA, and another run's CA."""
    d = tmp_path_factory.mktemp("pki")
    cert = issue_router_certificate(RUN, router_hosts("tls/127.0.0.1:1"))
    key, crt = write_router_files(d / "router", cert)
    ca = write_ca(d / "client", cert)
    other = write_ca(d / "other", issue_router_certificate(RUN, ["127.0.0.1"]))
    return {"key": key, "cert": crt, "ca": ca, "other_ca": other}


def test_a_tls_endpoint_needs_a_ca_and_a_ca_needs_a_tls_endpoint(pki, tmp_path):
    with pytest.raises(ValueError, match="is TLS but no CA certificate"):
        client_config("tls/127.0.0.1:7447")
    with pytest.raises(ValueError, match="is not TLS"):
        client_config("tcp/127.0.0.1:7447", root_ca=pki["ca"])
    with pytest.raises(ValueError, match="cannot read the CA certificate"):
        client_config("tls/127.0.0.1:7447", root_ca=tmp_path / "missing.pem")
    junk = tmp_path / "junk.pem"
    junk.write_text("not a certificate\n")
    with pytest.raises(ValueError, match="not a PEM certificate"):
        client_config("tls/127.0.0.1:7447", root_ca=junk)
    cfg = client_config("tls/127.0.0.1:7447", root_ca=pki["ca"])
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["root_ca_certificate"] == str(pki["ca"].resolve())
    assert tls["verify_name_on_connect"] is True


def test_a_router_on_tls_needs_its_key_and_certificate(pki, tmp_path):
    with pytest.raises(ValueError, match="listen_private_key or listen_certificate"):
        router_config("tls/127.0.0.1:7447")
    conf = tmp_path / "zenohd.json5"
    conf.write_text('{mode: "router", listen: {endpoints: ["tls/127.0.0.1:7447"]}}')
    with pytest.raises(ValueError, match=f"in {conf}"):
        router_config(None, file=conf)
    extra = {"transport": router_tls(pki["key"], pki["cert"])}
    cfg = router_config("tls/127.0.0.1:7447", extra=extra)
    tls = json.loads(cfg.get_json("transport/link/tls"))
    assert tls["listen_certificate"] == str(pki["cert"])
    router_config("tcp/127.0.0.1:7447")  # plain TCP needs none


# ---------------------------------------------------------------------- matrpo-access --tls


def _access(out: Path, *args: str) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "matrpo.access", "--out", str(out), "--agents", "2"]
    return subprocess.run(
        [*cmd, "--run-id", RUN, "--tls", *args], capture_output=True, text=True, timeout=60
    )


def _private_keys(directory: Path) -> list[str]:
    return sorted(
        p.relative_to(directory).as_posix()
        for p in directory.rglob("*")
        if p.is_file() and b"PRIVATE KEY" in p.read_bytes()
    )


def test_matrpo_access_tls_per_process_dirs(tmp_path):
    out = tmp_path / "out"
    done = _access(out, "--per-process-dirs", "--tls-host", "zenohd",
                   "--dictionary-path", "/matrpo/access/router/passwords.txt")  # fmt: skip
    assert done.returncode == 0, done.stderr
    tree = {p.relative_to(out).as_posix() for p in out.rglob("*")}
    expected = {"router", "router/zenohd.json5", "router/passwords.txt",
                f"router/{ROUTER_KEY_FILE}", f"router/{ROUTER_CERT_FILE}"}  # fmt: skip
    for user in users(2, "matrpo"):
        expected |= {user, f"{user}/{user}.json", f"{user}/{CA_FILE}"}
    assert tree == expected  # the router gets key + cert, each client only the CA
    for path in out.rglob("*"):
        mode = stat.S_IMODE(path.stat().st_mode)
        if path.is_dir():
            assert mode == 0o700, path
        elif path.name != "zenohd.json5":  # no secret in it
            assert mode == 0o600, path
    # the router's key is the only private key written: the CA's is gone
    assert _private_keys(out) == [f"router/{ROUTER_KEY_FILE}"]
    ca = (out / "agent_0" / CA_FILE).read_bytes()
    assert (out / "env_server" / CA_FILE).read_bytes() == ca
    _verify(ca, (out / "router" / ROUTER_CERT_FILE).read_bytes())
    creds = load_credentials(out / "agent_1" / "agent_1.json")
    assert creds["root_ca"] == str((out / "agent_1" / CA_FILE).resolve())
    cfg = zenoh.Config.from_file(str(out / "router" / "zenohd.json5"))
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tls/0.0.0.0:7447"]
    tls = json.loads(cfg.get_json("transport/link/tls"))
    # the paths the router reads them at: next to --dictionary-path
    assert tls["listen_private_key"] == f"/matrpo/access/router/{ROUTER_KEY_FILE}"
    assert tls["listen_certificate"] == f"/matrpo/access/router/{ROUTER_CERT_FILE}"
    assert json.loads(cfg.get_json("transport/link/rx/max_message_size")) > 0


@pytest.mark.parametrize(
    "args,problem",
    [
        ([], "every interface"),
        (["--listen", "tcp/127.0.0.1:7447"], "must listen on a tls/ endpoint"),
        (["--tls-host", "env_server"], "no underscores"),
        (["--listen", "tls/127.0.0.1:7447", "--tls-days", "0"], "1 to 3650 days"),
        (["--listen", "tls/127.0.0.1:7447", "--tls-days", "100000000"], "1 to 3650 days"),
    ],
)
def test_matrpo_access_tls_refuses_bad_input(tmp_path, args, problem):
    done = _access(tmp_path / "out", *args)
    assert done.returncode == 2
    assert problem in done.stderr
    assert not (tmp_path / "out").exists()  # nothing half-written


def test_matrpo_access_tls_host_without_tls_is_refused(tmp_path):
    cmd = [sys.executable, "-m", "matrpo.access", "--out", str(tmp_path / "o"), "--run-id", RUN]
    done = subprocess.run([*cmd, "--tls-host", "a"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "need --tls" in done.stderr
    done = subprocess.run([*cmd, "--listen", "tls/127.0.0.1:1"], capture_output=True, text=True,
                          timeout=60)  # fmt: skip
    assert done.returncode == 2 and "give --tls" in done.stderr


# ---------------------------------------------------------------------- a real router


@pytest.fixture(scope="module")
def tls_router(tmp_path_factory) -> Iterator[tuple[str, Path, Path]]:
    """``python -m bus.router`` from matrpo-access --tls's zenohd.json5 on tls/127.0.0.1:PORT
    (authentication and the access policy on); (endpoint, access dir, another run's dir)."""
    root = tmp_path_factory.mktemp("tls-run")
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    for name in ("run", "other"):
        done = _access(root / name, "--listen", endpoint)
        assert done.returncode == 0, done.stderr
    proc = spawn("-m", "bus.router", "--config", str(root / "run" / "zenohd.json5"))
    try:
        if not wait_until(lambda: port_open(port) or proc.poll() is not None, 10):
            raise RuntimeError("TLS router did not come up")
        assert proc.poll() is None, proc.communicate(timeout=5)
        yield endpoint, root / "run", root / "other"
        assert proc.poll() is None, "router died during the tests"
    finally:
        kill(proc)


def _open(endpoint: str, creds_file: Path, **override) -> Bus:
    auth = load_credentials(creds_file) | override
    return Bus.client(endpoint, name=auth["user"], **auth).open()


def test_clients_with_the_runs_ca_exchange_messages_over_tls(tls_router):
    endpoint, run, _ = tls_router
    key = obs_key(RUN, 0)
    with (
        _open(endpoint, run / "env_server.json") as env,
        _open(endpoint, run / "agent_0.json") as a0,
    ):
        a0.subscribe(key)
        time.sleep(0.3)
        deliver(env, key, a0)


def test_a_client_with_another_runs_ca_is_refused(tls_router):
    endpoint, run, other = tls_router
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        _open(endpoint, run / "agent_0.json", root_ca=str(other / CA_FILE))
    assert time.monotonic() - t0 < 5  # refused at the handshake, not a timeout
    # another run's whole credentials (its CA and password) fail alike
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        _open(endpoint, other / "agent_0.json")
    # positive control: the same user with this run's CA opens
    with _open(endpoint, run / "agent_0.json"):
        pass


def test_a_tcp_client_cannot_reach_a_tls_only_router(tls_router):
    endpoint, run, _ = tls_router
    creds = load_credentials(run / "agent_0.json")
    del creds["root_ca"]
    tcp = endpoint.replace("tls/", "tcp/", 1)
    t0 = time.monotonic()
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        Bus.client(tcp, name="plain", **creds).open()
    assert time.monotonic() - t0 < 15


# ---------------------------------------------------------------------- on the wire


class Tap:
    """A TCP relay on 127.0.0.1 that records every byte between a client and a router."""

    def __init__(self, target_port: int) -> None:
        self.target = ("127.0.0.1", target_port)
        self.server = socket.create_server(("127.0.0.1", 0))
        self.server.settimeout(0.2)
        self.port = self.server.getsockname()[1]
        self.seen = bytearray()
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._accept, daemon=True)]
        self.threads[0].start()

    def _accept(self) -> None:
        while not self.stop.is_set():
            try:
                client, _ = self.server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            upstream = socket.create_connection(self.target, timeout=5)
            for a, b in ((client, upstream), (upstream, client)):
                t = threading.Thread(target=self._pipe, args=(a, b), daemon=True)
                t.start()
                self.threads.append(t)

    def _pipe(self, src: socket.socket, dst: socket.socket) -> None:
        src.settimeout(0.2)
        try:
            while not self.stop.is_set():
                try:
                    data = src.recv(65536)
                except TimeoutError:
                    continue
                if not data:
                    break
                with self.lock:
                    self.seen += data
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                with contextlib.suppress(OSError):
                    s.shutdown(socket.SHUT_RDWR)

    def close(self) -> bytes:
        self.stop.set()
        self.server.close()
        for t in self.threads:
            t.join(timeout=5)
        with self.lock:
            return bytes(self.seen)


def _tapped_put(tap_endpoint: str, router_endpoint: str, auth: dict, key: str) -> None:
    """Put MARKER from a client behind the tap; a direct client must receive it."""
    with Bus.client(router_endpoint, name="rx", **auth["rx"]).open() as rx:
        rx.subscribe(key)
        with Bus.client(tap_endpoint, name="tx", **auth["tx"]).open() as tx:
            time.sleep(0.3)
            deadline = time.monotonic() + 5
            got = None
            while got is None:
                assert time.monotonic() < deadline, "the message never arrived"
                tx.put(key, MARKER)
                got = rx.recv(key, timeout=0.2)
            assert got[1] == MARKER


def test_a_listener_on_the_path_sees_no_message_over_tls(tls_router):
    endpoint, run, _ = tls_router
    port = int(endpoint.rsplit(":", 1)[1])
    key = obs_key(RUN, 0)
    tap = Tap(port)
    try:
        auth = {"tx": load_credentials(run / "env_server.json"),
                "rx": load_credentials(run / "agent_0.json")}  # fmt: skip
        _tapped_put(f"tls/127.0.0.1:{tap.port}", endpoint, auth, key)
    finally:
        seen = tap.close()
    assert len(seen) > 1000  # the handshake and the messages went through the tap
    assert MARKER not in seen
    assert key.encode() not in seen  # nor the key expression
    # positive control: the same through a plain TCP router is readable on the path
    plain_port = free_port()
    router = start_router(plain_port)
    tap = Tap(plain_port)
    try:
        _tapped_put(f"tcp/127.0.0.1:{tap.port}", f"tcp/127.0.0.1:{plain_port}",
                    {"tx": {}, "rx": {}}, key)  # fmt: skip
    finally:
        seen = tap.close()
        kill(router)
    assert MARKER in seen


def test_a_router_certificate_that_does_not_name_the_dialled_host_is_refused(tmp_path):
    """verify_name_on_connect: the client trusts the CA, but the certificate names another
    host, so the handshake fails; with the name check switched off in a raw zenoh config
    the same client connects (the refusal is the name check's, nothing else)."""
    cert = issue_router_certificate(RUN, ["router.invalid"])  # no local name in it
    key, crt = write_router_files(tmp_path / "router", cert)
    ca = write_ca(tmp_path / "client", cert)
    port = free_port()
    endpoint = f"tls/127.0.0.1:{port}"
    config = tmp_path / "router.json5"
    config.write_text(
        json.dumps(
            {
                "mode": "router",
                "listen": {"endpoints": [endpoint]},
                "scouting": {"multicast": {"enabled": False}},
                "transport": router_tls(key, crt),
            }
        )
    )
    proc = spawn("-m", "bus.router", "--config", str(config))
    try:
        assert wait_until(lambda: port_open(port) or proc.poll() is not None, 10)
        assert proc.poll() is None, proc.communicate(timeout=5)
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(client_config(endpoint, root_ca=ca))
        loose = client_config(endpoint, root_ca=ca)
        loose.insert_json5("transport/link/tls/verify_name_on_connect", "false")
        session = zenoh.open(loose)
        session.close()
    finally:
        kill(proc)
