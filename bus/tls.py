"""TLS between the router and its clients: a per-run certificate authority (issue 16).

:func:`issue_router_certificate` makes a fresh CA (EC P-256) for one run, signs with it one
server certificate for the router, whose subject alternative names are the host names and
addresses clients connect to, and forgets the CA's private key: nothing else can ever be
signed by it, so a client that trusts only this CA (zenoh's ``root_ca_certificate``) talks only
to this run's router. The files it writes (all mode 0600, directories 0700):

- :data:`ROUTER_KEY_FILE` (the router's private key, PKCS#8 PEM) and :data:`ROUTER_CERT_FILE`
  (its certificate) for the router's ``transport/link/tls/listen_private_key`` and
  ``listen_certificate``;
- :data:`CA_FILE` (the CA's certificate, no secret) for each client's
  ``transport/link/tls/root_ca_certificate``.

Pure ``cryptography`` code, no zenoh import; :mod:`bus.config` puts the paths into the zenoh
configs (:func:`bus.config.client_config` ``root_ca``, :func:`router_tls`).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import re
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from run_contract.rundir import PRIVATE_FILE, atomic_write

CA_FILE = "ca.pem"
"""A client's copy of the run CA's certificate (its ``root_ca_certificate``)."""
ROUTER_KEY_FILE = "router_key.pem"
ROUTER_CERT_FILE = "router_cert.pem"
LOCAL_HOSTS = ("localhost", "127.0.0.1", "::1")
"""Always in the router certificate's names: a process on the router's own host."""
DEFAULT_DAYS = 90
MAX_DAYS = 3650
"""a run's certificates are valid for at most ten years (beyond, dates overflow)."""
CLOCK_SKEW = datetime.timedelta(minutes=10)
"""Certificates are valid from this long before they are made (hosts' clocks differ)."""
TLS_PROTOCOLS = ("tls", "quic")
"""zenoh's link protocols that use ``transport/link/tls`` (only ``tls/`` is generated here)."""

_LABEL = r"[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
_DNS_NAME = re.compile(rf"{_LABEL}(?:\.{_LABEL})*")


def protocol(endpoint: str) -> str:
    """The protocol of a zenoh endpoint (``tls`` of ``tls/10.0.0.1:7447``)."""
    return endpoint.partition("/")[0].lower()


def is_tls(endpoint: str) -> bool:
    """True for an endpoint whose link is TLS (``tls/...``, ``quic/...``)."""
    return protocol(endpoint) in TLS_PROTOCOLS


def endpoint_host(endpoint: str) -> str:
    """The host part of ``proto/HOST:PORT`` (IPv6 without brackets); ValueError if none."""
    rest = endpoint.partition("/")[2]
    address = re.split(r"[?#]", rest, maxsplit=1)[0]
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit():
        raise ValueError(f"endpoint {endpoint!r}: expected PROTO/HOST:PORT")
    return host[1:-1] if host.startswith("[") and host.endswith("]") else host


def is_wildcard(host: str) -> bool:
    """True for a listen-on-every-interface address (0.0.0.0, ::), which no client dials."""
    try:
        return ipaddress.ip_address(host).is_unspecified
    except ValueError:
        return False


def subject_name(host: str) -> x509.GeneralName:
    """The subject alternative name for ``host``: an IP address or a DNS name.

    A DNS name must be letters, digits and hyphens in dot-separated labels: rustls (zenoh's
    TLS) refuses others, e.g. an underscore as in ``env_server``.
    """
    if not isinstance(host, str) or not host:
        raise ValueError(f"invalid TLS host name {host!r}")
    try:
        address = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        if not _DNS_NAME.fullmatch(host) or len(host) > 253:
            raise ValueError(
                f"invalid TLS host name {host!r}: give an IP address or a DNS name of letters, "
                "digits and hyphens (no underscores)"
            ) from None
        return x509.DNSName(host.lower())
    if address.is_unspecified:
        raise ValueError(
            f"TLS host {host!r} is a wildcard address: name the address clients connect to"
        )
    return x509.IPAddress(address)


def router_hosts(listen: str, extra: Iterable[str] = ()) -> list[str]:
    """The names the router certificate holds: ``extra``, the host of ``listen`` unless it is a
    wildcard, and :data:`LOCAL_HOSTS`; in that order, without repeats. ValueError for a
    wildcard ``listen`` without ``extra`` (remote clients could verify no name)."""
    extra = list(extra)
    host = endpoint_host(listen)
    if is_wildcard(host) and not extra:
        raise ValueError(
            f"the router listens on {listen} (every interface): name each host name or address "
            "clients connect to (--tls-host), the router's certificate must hold it"
        )
    names = [*extra, *([] if is_wildcard(host) else [host]), *LOCAL_HOSTS]
    out: list[str] = []
    for name in names:
        subject_name(name)  # validates
        if name.lower() not in (n.lower() for n in out):
            out.append(name)
    return out


@dataclass(frozen=True)
class RouterCertificate:
    """A run's CA certificate and the router's key and certificate, PEM-encoded."""

    ca_pem: bytes
    key_pem: bytes
    """the router's private key (PKCS#8, unencrypted): a secret."""
    cert_pem: bytes
    hosts: tuple[str, ...]


def issue_router_certificate(
    run_id: str, hosts: Sequence[str], days: int = DEFAULT_DAYS
) -> RouterCertificate:
    """A fresh CA for run ``run_id`` and a router certificate it signs for ``hosts``.

    The CA's private key exists only inside this call: after signing it is dropped, never
    written, so the CA can sign nothing else.
    """
    if isinstance(days, bool) or not isinstance(days, int) or not 1 <= days <= MAX_DAYS:
        raise ValueError(f"certificate validity must be 1 to {MAX_DAYS} days, got {days!r}")
    names = [subject_name(h) for h in hosts]
    if not names:
        raise ValueError("the router certificate needs at least one host name")
    now = datetime.datetime.now(datetime.UTC)
    start, end = now - CLOCK_SKEW, now + datetime.timedelta(days=days)
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"matrpo run CA {run_id}"[:64])])
    ca_ski = x509.SubjectKeyIdentifier.from_public_key(ca_key.public_key())
    ca = (
        _builder(ca_name, ca_name, ca_key.public_key(), start, end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(_key_usage(cert_sign=True), critical=True)
        .add_extension(ca_ski, critical=False)
        .sign(ca_key, hashes.SHA256())
    )
    key = ec.generate_private_key(ec.SECP256R1())
    leaf_name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, hosts[0][:64])])
    cert = (
        _builder(leaf_name, ca_name, key.public_key(), start, end)
        .add_extension(x509.SubjectAlternativeName(names), critical=False)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(_key_usage(cert_sign=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
        .add_extension(
            x509.AuthorityKeyIdentifier.from_issuer_subject_key_identifier(ca_ski), critical=False
        )
        .sign(ca_key, hashes.SHA256())
    )
    del ca_key  # never written: the CA signs this one certificate only
    pem = serialization.Encoding.PEM
    return RouterCertificate(
        ca_pem=ca.public_bytes(pem),
        key_pem=key.private_bytes(
            pem, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
        ),
        cert_pem=cert.public_bytes(pem),
        hosts=tuple(hosts),
    )


def _builder(
    subject: x509.Name,
    issuer: x509.Name,
    public_key: ec.EllipticCurvePublicKey,
    start: datetime.datetime,
    end: datetime.datetime,
) -> x509.CertificateBuilder:
    """A certificate of ``subject``'s key by ``issuer``, valid from ``start`` to ``end``."""
    return (
        x509.CertificateBuilder()
        .subject_name(subject)
        .issuer_name(issuer)
        .public_key(public_key)
        .serial_number(x509.random_serial_number())
        .not_valid_before(start)
        .not_valid_after(end)
    )


def _key_usage(*, cert_sign: bool) -> x509.KeyUsage:
    return x509.KeyUsage(
        digital_signature=not cert_sign,
        content_commitment=False,
        key_encipherment=False,
        data_encipherment=False,
        key_agreement=False,
        key_cert_sign=cert_sign,
        crl_sign=cert_sign,
        encipher_only=False,
        decipher_only=False,
    )


def write_private_bytes(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically, 0600 (replacing, never following, a link that
    was there), in a 0700 directory."""
    path.parent.mkdir(parents=True, exist_ok=True)
    os.chmod(path.parent, 0o700)
    atomic_write(path, data, mode=PRIVATE_FILE)
    return path


def write_router_files(directory: Path, cert: RouterCertificate) -> tuple[Path, Path]:
    """The router's key and certificate in ``directory``; (key path, certificate path)."""
    key = write_private_bytes(directory / ROUTER_KEY_FILE, cert.key_pem)
    crt = write_private_bytes(directory / ROUTER_CERT_FILE, cert.cert_pem)
    return key, crt


def write_ca(directory: Path, cert: RouterCertificate) -> Path:
    """The CA certificate ``directory/ca.pem`` for the clients reading ``directory``."""
    return write_private_bytes(directory / CA_FILE, cert.ca_pem)


def check_pem_certificate(path: str | Path, what: str = "CA certificate") -> Path:
    """``path`` if it is a readable file holding a PEM certificate; ValueError naming it
    otherwise (zenoh's own error would only say it cannot connect)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ValueError(f"cannot read the {what} {path}: {exc.strerror or exc}") from None
    try:
        x509.load_pem_x509_certificate(data)
    except ValueError:
        raise ValueError(f"{path}: not a PEM certificate (the {what})") from None
    return path
