"""Zenoh configs and certificates for a swarm spread over hosts, one router per host.

Every host (the ground station, each UAV) runs its own zenoh router (`skein router`);
its processes connect to it as clients on loopback. The routers form a mesh over the
network: each connects to the ground router and to every UAV router before it in the
fleet's order (so every pair is linked once, and plans and states between UAVs never
depend on the ground). All links are mutual TLS on certificates of one CA made for the
run (comms.certs): a client's certificate carries its name (a UAV id, "leader",
"operator"); each router has a certificate of its own, `router-<host>`, whose subject
alternative names are its host's address and loopback (a connecting side checks them).

Access control (comms.acl's swarm rules, in every router): a client is held to its
certificate's rules by the router it connects to, whichever that is. A router's
certificate is a subject of its own that may forward anything under `skein/<swarm>/`:
data from another router was already checked where it entered the mesh, at the router
of the client that wrote it. So a UAV's certificate still cannot write another UAV's
keys, on any router, and data flows UAV to UAV through two routers.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cryptography import x509
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric import ec

from comms.acl import swarm_access_control
from comms.certs import OPERATOR_CN, Issued, SwarmCerts, make_leaf, write_swarm_certs
from comms.config import merge_settings, mtls_settings
from comms.keys import SwarmKeys

ROUTER_PORT = 7447
"""Every host's router listens on this TCP port (its address and loopback)."""
ROUTER_PREFIX = "router-"
GROUND = "ground"
MESH_LEASE_MS = 3000
"""Lease of every mesh link and client session [ms]: a silent link is dropped after this."""

_ROUTER_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable",
                    "reply", "liveliness_token", "declare_liveliness_subscriber",
                    "liveliness_query"]


def router_cn(host: str) -> str:
    """The certificate name of `host`'s router."""
    return f"{ROUTER_PREFIX}{host}"


def mesh_access_control(swarm: str, uav_ids: Sequence[str], routers: Sequence[str], *,
                        operator_cn: str = OPERATOR_CN) -> dict[str, Any]:
    """comms.acl's swarm rules plus one subject, the routers' certificates (`routers`:
    their CNs), allowed every message both ways on the swarm's keys."""
    acl = swarm_access_control(swarm, uav_ids, operator_cn=operator_cn)
    acl["rules"].append({"id": "router-forward", "messages": list(_ROUTER_MESSAGES),
                         "flows": ["ingress", "egress"], "permission": "allow",
                         "key_exprs": [SwarmKeys(swarm).everything()]})
    acl["subjects"].append({"id": "routers", "cert_common_names": list(routers)})
    acl["policies"].append({"id": "routers", "rules": ["router-forward"],
                            "subjects": ["routers"]})
    return dict(acl)


def _load_ca(certs: SwarmCerts) -> Issued:
    certificate = x509.load_pem_x509_certificate(certs.ca.read_bytes())
    key = serialization.load_pem_private_key(certs.directory.joinpath("ca.key").read_bytes(),
                                             password=None)
    if not isinstance(key, ec.EllipticCurvePrivateKey):
        raise ValueError(f"{certs.directory / 'ca.key'}: not an EC key")
    return Issued(certificate.subject.rfc4514_string(), certificate, key)


def write_mesh_certs(directory: Path, swarm: str, uav_ids: Sequence[str],
                     addresses: Mapping[str, str], *, days: int = 2) -> SwarmCerts:
    """comms.certs' swarm certificates, plus `router-<host>.pem/.key` for every host in
    `addresses` (host -> its address), valid for that address and loopback."""
    base = write_swarm_certs(directory, swarm, uav_ids, days=days, overwrite=True)
    ca = _load_ca(base)
    names = list(base.names)
    for host, address in addresses.items():
        name = router_cn(host)
        leaf = make_leaf(ca, name, hosts=(address, "127.0.0.1", "localhost"), days=days)
        for path, data in ((base.certificate(name), leaf.certificate_pem()),
                           (base.key(name), leaf.key_pem())):
            path.write_bytes(data)
            path.chmod(0o600 if path.suffix == ".key" else 0o644)
        names.append(name)
    return SwarmCerts(directory, tuple(names))


def endpoint(address: str, port: int = ROUTER_PORT) -> str:
    return f"tls/{address}:{port}"


@dataclass(frozen=True)
class MeshPlan:
    """Which router connects to which: hosts in order (the ground first), each to every
    one before it."""

    hosts: tuple[str, ...]
    addresses: Mapping[str, str]
    ports: Mapping[str, int] = field(default_factory=dict)
    """A host's router port if not ROUTER_PORT (several routers on one address)."""

    def port(self, host: str) -> int:
        return self.ports.get(host, ROUTER_PORT)

    def endpoint(self, host: str) -> str:
        return endpoint(self.addresses[host], self.port(host))

    def connects(self, host: str) -> list[str]:
        index = self.hosts.index(host)
        return [self.endpoint(h) for h in self.hosts[:index]]


def router_settings(certs: SwarmCerts, plan: MeshPlan, host: str, acl: Mapping[str, Any],
                    *, lease_ms: int = MESH_LEASE_MS) -> dict[str, Any]:
    """The zenoh config of `host`'s router: mTLS on its own certificate, listening on its
    address and loopback, connecting to the routers before it, the mesh's access control."""
    name = router_cn(host)
    listen = list(dict.fromkeys([plan.endpoint(host), endpoint("127.0.0.1", plan.port(host))]))
    settings = mtls_settings(certs.ca.resolve(), certs.certificate(name).resolve(),
                             certs.key(name).resolve(), mode="router", listen=listen,
                             connect=plan.connects(host), lease_ms=lease_ms)
    return merge_settings(settings, {
        "scouting": {"gossip": {"enabled": False}},
        "access_control": dict(acl),
    })


def client_settings(certs: SwarmCerts, name: str, router: str, *,
                    lease_ms: int = MESH_LEASE_MS) -> dict[str, Any]:
    """A client with certificate `name` of the router at endpoint `router`."""
    return mtls_settings(certs.ca.resolve(), certs.certificate(name).resolve(),
                         certs.key(name).resolve(), connect=[router], lease_ms=lease_ms)


def write_json5(path: Path, settings: Mapping[str, Any]) -> Path:
    path.write_text(json.dumps(settings, indent=1) + "\n")
    return path


__all__ = [
    "GROUND",
    "MESH_LEASE_MS",
    "ROUTER_PORT",
    "MeshPlan",
    "client_settings",
    "endpoint",
    "mesh_access_control",
    "router_cn",
    "router_settings",
    "write_json5",
    "write_mesh_certs",
]
