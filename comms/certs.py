"""Certificates for a swarm's mTLS: one CA, one certificate per UAV, the leader and the
router (the `cryptography` package; ECDSA P-256, SHA-256).

The common name (CN) of each certificate is who it is: a UAV id, the leader's id, or
"router"; the router's access control (comms.acl) grants by it. Every certificate is
both a server and a client certificate (zenoh peers and clients may do either) with
the subject alternative names given (the router's host names and addresses: a client
checks the router's certificate against the endpoint's host).

    ca = make_ca("demo")
    leaf = make_leaf(ca, "uav1", hosts=("localhost", "127.0.0.1"))
    write_swarm_certs(Path("tls"), "demo", ["uav1", "uav2"])   # ca.pem, uav1.pem, uav1.key ...

Private keys are written unencrypted with mode 0600 (a service reads them at start).
"""

from __future__ import annotations

import datetime
import ipaddress
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

from comms.keys import validate_id

ROUTER_CN = "router"
OPERATOR_CN = "operator"
"""The operator's certificate name (`skein ctl`): it may write the operator's commands only."""
DEFAULT_DAYS = 365
DEFAULT_HOSTS = ("localhost", "127.0.0.1")


class CertError(ValueError):
    """Certificates could not be made or written."""


@dataclass(frozen=True)
class Issued:
    """A certificate and its private key."""

    name: str
    certificate: x509.Certificate
    key: ec.EllipticCurvePrivateKey

    def certificate_pem(self) -> bytes:
        return self.certificate.public_bytes(serialization.Encoding.PEM)

    def key_pem(self) -> bytes:
        return self.key.private_bytes(serialization.Encoding.PEM,
                                      serialization.PrivateFormat.PKCS8,
                                      serialization.NoEncryption())


def _name(cn: str, swarm: str | None = None) -> x509.Name:
    attrs = [x509.NameAttribute(NameOID.COMMON_NAME, cn)]
    if swarm is not None:
        attrs.append(x509.NameAttribute(NameOID.ORGANIZATIONAL_UNIT_NAME, f"skein {swarm}"))
    return x509.Name(attrs)


def _window(days: int) -> tuple[datetime.datetime, datetime.datetime]:
    if not 0 < days <= 3650:
        raise CertError(f"days must be in 1..3650, got {days}")
    now = datetime.datetime.now(datetime.UTC)
    return now - datetime.timedelta(minutes=5), now + datetime.timedelta(days=days)


def make_ca(swarm: str, *, days: int = DEFAULT_DAYS) -> Issued:
    """A self-signed CA for the swarm (CN `skein-<swarm>-ca`)."""
    swarm = validate_id(swarm, "swarm id")
    key = ec.generate_private_key(ec.SECP256R1())
    name = _name(f"skein-{swarm}-ca", swarm)
    start, end = _window(days)
    cert = (
        x509.CertificateBuilder()
        .subject_name(name).issuer_name(name).public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=False, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=True, crl_sign=True,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.SubjectKeyIdentifier.from_public_key(key.public_key()),
                       critical=False)
        .sign(key, hashes.SHA256())
    )
    return Issued(name.rfc4514_string(), cert, key)


def _san(hosts: Iterable[str]) -> x509.SubjectAlternativeName:
    names: list[x509.GeneralName] = []
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            if not host or any(c.isspace() for c in host):
                raise CertError(f"not a host name or address: {host!r}") from None
            names.append(x509.DNSName(host))
    return x509.SubjectAlternativeName(names)


def make_leaf(ca: Issued, name: str, *, hosts: Sequence[str] = DEFAULT_HOSTS,
              days: int = DEFAULT_DAYS) -> Issued:
    """A certificate with CN `name` signed by `ca`, for server and client use."""
    name = validate_id(name, "certificate name")
    key = ec.generate_private_key(ec.SECP256R1())
    start, end = _window(days)
    builder = (
        x509.CertificateBuilder()
        .subject_name(_name(name)).issuer_name(ca.certificate.subject)
        .public_key(key.public_key())
        .serial_number(x509.random_serial_number())
        .not_valid_before(start).not_valid_after(end)
        .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
        .add_extension(x509.KeyUsage(
            digital_signature=True, content_commitment=False, key_encipherment=False,
            data_encipherment=False, key_agreement=False, key_cert_sign=False, crl_sign=False,
            encipher_only=False, decipher_only=False), critical=True)
        .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH,
                                              ExtendedKeyUsageOID.CLIENT_AUTH]), critical=False)
        .add_extension(x509.AuthorityKeyIdentifier.from_issuer_public_key(
            ca.key.public_key()), critical=False)
    )
    if hosts:
        builder = builder.add_extension(_san(hosts), critical=False)
    return Issued(name, builder.sign(ca.key, hashes.SHA256()), key)


def common_name(certificate: x509.Certificate) -> str:
    """The certificate's CN."""
    values = certificate.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    return str(values[0].value) if values else ""


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.chmod(path, mode)


@dataclass(frozen=True)
class SwarmCerts:
    """Where `write_swarm_certs` put each file."""

    directory: Path
    names: tuple[str, ...]

    @property
    def ca(self) -> Path:
        return self.directory / "ca.pem"

    def certificate(self, name: str) -> Path:
        return self.directory / f"{name}.pem"

    def key(self, name: str) -> Path:
        return self.directory / f"{name}.key"


def write_swarm_certs(directory: Path, swarm: str, uav_ids: Iterable[str], *,
                      leader_id: str = "leader", operator_id: str = OPERATOR_CN,
                      router_hosts: Sequence[str] = DEFAULT_HOSTS,
                      hosts: Sequence[str] = DEFAULT_HOSTS, days: int = DEFAULT_DAYS,
                      overwrite: bool = False) -> SwarmCerts:
    """A CA (`ca.pem`, its key `ca.key`) and `<name>.pem` / `<name>.key` for every UAV,
    the leader, the operator (`skein ctl`) and the router, in `directory`. Refuses to
    overwrite unless asked."""
    uavs = [validate_id(u, "uav id") for u in uav_ids]
    leader_id = validate_id(leader_id, "leader id")
    operator_id = validate_id(operator_id, "operator id")
    names = (*uavs, leader_id, operator_id, ROUTER_CN)
    if len(set(names)) != len(names):
        raise CertError(f"names must be distinct (UAVs, leader, operator, {ROUTER_CN!r}): "
                        f"{names}")
    directory.mkdir(parents=True, exist_ok=True)
    targets = [directory / "ca.pem", directory / "ca.key"]
    targets += [directory / f"{n}.{ext}" for n in names for ext in ("pem", "key")]
    existing = [str(t) for t in targets if t.exists()]
    if existing and not overwrite:
        raise CertError(f"{existing[0]} exists (and {len(existing) - 1} more); "
                        "choose another directory or overwrite")
    ca = make_ca(swarm, days=days)
    _write(directory / "ca.pem", ca.certificate_pem(), 0o644)
    _write(directory / "ca.key", ca.key_pem(), 0o600)
    for n in names:
        leaf = make_leaf(ca, n, hosts=router_hosts if n == ROUTER_CN else hosts, days=days)
        _write(directory / f"{n}.pem", leaf.certificate_pem(), 0o644)
        _write(directory / f"{n}.key", leaf.key_pem(), 0o600)
    return SwarmCerts(directory, names)


def write_swarm_configs(certs: SwarmCerts, swarm: str, uav_ids: Sequence[str], *,
                        leader_id: str = "leader", operator_id: str = OPERATOR_CN,
                        connect: Sequence[str],
                        listen: Sequence[str], install_dir: Path | None = None,
                        lease_ms: int = 3000) -> list[Path]:
    """zenoh configs next to the certificates: `zenoh-router.json5` (mTLS and the
    swarm's access control, comms.acl) and `zenoh-<name>.json5` for every UAV, the
    leader and the operator (clients of the routers at `connect`). Paths in them point at
    `install_dir` (default: where the certificates are)."""
    import json

    from comms.acl import swarm_access_control
    from comms.config import merge_settings, mtls_settings

    where = install_dir if install_dir is not None else certs.directory.resolve()
    ca = where / "ca.pem"
    written: list[Path] = []
    for name in (*uav_ids, leader_id, operator_id):
        settings = mtls_settings(ca, where / f"{name}.pem", where / f"{name}.key",
                                 connect=list(connect), lease_ms=lease_ms)
        path = certs.directory / f"zenoh-{name}.json5"
        path.write_text(json.dumps(settings, indent=1) + "\n")
        written.append(path)
    router = merge_settings(
        mtls_settings(ca, where / f"{ROUTER_CN}.pem", where / f"{ROUTER_CN}.key",
                      mode="router", listen=list(listen), lease_ms=lease_ms),
        {"access_control": swarm_access_control(swarm, uav_ids, leader_cn=leader_id,
                                                operator_cn=operator_id)})
    path = certs.directory / "zenoh-router.json5"
    path.write_text(json.dumps(router, indent=1) + "\n")
    written.append(path)
    return written


__all__ = [
    "DEFAULT_HOSTS",
    "OPERATOR_CN",
    "ROUTER_CN",
    "CertError",
    "Issued",
    "SwarmCerts",
    "common_name",
    "make_ca",
    "make_leaf",
    "write_swarm_certs",
    "write_swarm_configs",
]
