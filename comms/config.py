"""Zenoh session configuration: from a file for deployment, or built for loopback tests.

A file (JSON5, JSON or YAML, read by zenoh's own `Config.from_file`) is passed through
whole, so every zenoh setting works: router endpoints, TLS and mTLS
(`transport/link/tls`), user/password (`transport/auth/usrpwd`), `access_control`.
zenoh refuses unknown keys; the error is re-raised as one line naming the file.

Loopback (tests, `skein swarm` on one machine): one "hub" peer listens on
`tcp/127.0.0.1:PORT`, the others connect to it. Every peer also listens on an
ephemeral loopback port of its own: zenoh peers do not forward data for one another,
so the peers that joined through the hub must learn each other's locators (gossip) and
connect directly, forming a full mesh that survives the hub's exit.
"""

from __future__ import annotations

import copy
import json
import os
import socket
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import zenoh

LOOPBACK_HOST = "127.0.0.1"
#: Lease on loopback, ms: a peer that goes silent is dropped after this (zenoh's
#: default is 10 000). A killed process is seen at once: its socket closes.
LOOPBACK_LEASE_MS = 1000
CONFIG_SUFFIXES = (".json5", ".json", ".yaml", ".yml")


class CommsConfigError(ValueError):
    """A zenoh configuration could not be read or was refused."""


def zenoh_error_text(error: Exception) -> str:
    """zenoh's error text without its Rust source location."""
    text = str(error).strip()
    cut = text.rfind(" at /")
    return (text[:cut] if cut > 0 else text).replace("\n", " ")


def config_from_file(path: str | os.PathLike[str]) -> zenoh.Config:
    """Load a zenoh config file (every setting passed through to zenoh)."""
    path = Path(path)
    if path.suffix not in CONFIG_SUFFIXES:
        raise CommsConfigError(
            f"{path}: zenoh config must end in one of {', '.join(CONFIG_SUFFIXES)}"
        )
    if not path.is_file():
        raise CommsConfigError(f"{path}: no such zenoh config file")
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as error:
        raise CommsConfigError(f"{path}: zenoh refused it: {zenoh_error_text(error)}") from None


def config_from_mapping(settings: Mapping[str, Any]) -> zenoh.Config:
    """A zenoh config from a nested mapping with the file's structure."""
    try:
        return zenoh.Config.from_json5(json.dumps(settings))
    except (TypeError, ValueError) as error:
        raise CommsConfigError(f"zenoh config is not JSON: {error}") from None
    except zenoh.ZError as error:
        raise CommsConfigError(f"zenoh refused the config: {zenoh_error_text(error)}") from None


def loopback_settings(
    hub_port: int,
    *,
    hub: bool,
    lease_ms: int = LOOPBACK_LEASE_MS,
    protocol: str = "tcp",
    host: str = LOOPBACK_HOST,
) -> dict[str, Any]:
    """Settings of a peer on one machine. The hub listens on `hub_port`; every other peer
    connects to it and listens on a port of its own (port 0: the system picks).

    Multicast scouting is off (nothing leaves loopback); gossip stays on so the peers
    find each other through the hub. `protocol` "tls" needs `transport/link/tls` added.
    """
    if not 0 < hub_port < 65536:
        raise CommsConfigError(f"hub_port must be in 1..65535, got {hub_port}")
    if lease_ms < 100:
        raise CommsConfigError(f"lease_ms must be >= 100, got {lease_ms}")
    hub_endpoint = f"{protocol}/{host}:{hub_port}"
    return {
        "mode": "peer",
        "listen": {"endpoints": [hub_endpoint] if hub else [f"{protocol}/{host}:0"]},
        "connect": {"endpoints": [] if hub else [hub_endpoint]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"link": {"tx": {"lease": lease_ms}}},
    }


def mtls_settings(
    ca: str | os.PathLike[str],
    certificate: str | os.PathLike[str],
    key: str | os.PathLike[str],
    *,
    mode: str = "client",
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    lease_ms: int = LOOPBACK_LEASE_MS,
) -> dict[str, Any]:
    """Settings of a session over mutual TLS: it presents `certificate` (its common name
    is who it is to the router's access control, comms.acl) and trusts the CA `ca`.
    A client connects to `connect`; a router (`mode` "router") listens on `listen` and,
    given `connect`, also connects to other routers there, presenting the same certificate
    (router-to-router links are mutually authenticated too)."""
    if mode not in ("client", "peer", "router"):
        raise CommsConfigError(f"mode must be client, peer or router, got {mode!r}")
    if lease_ms < 100:
        raise CommsConfigError(f"lease_ms must be >= 100, got {lease_ms}")
    paths = {"root_ca_certificate": str(ca), "enable_mtls": True}
    if mode == "router" or listen:
        paths |= {"listen_certificate": str(certificate), "listen_private_key": str(key)}
    if mode != "router" or connect:
        paths |= {"connect_certificate": str(certificate), "connect_private_key": str(key)}
    return {
        "mode": mode,
        "listen": {"endpoints": list(listen or [])},
        "connect": {"endpoints": list(connect or []), "timeout_ms": -1},
        "scouting": {"multicast": {"enabled": False}},
        "transport": {"link": {"tx": {"lease": lease_ms}, "tls": paths}},
    }


def loopback_config(hub_port: int, *, hub: bool, lease_ms: int = LOOPBACK_LEASE_MS) -> zenoh.Config:
    """`loopback_settings` as a zenoh.Config."""
    return config_from_mapping(loopback_settings(hub_port, hub=hub, lease_ms=lease_ms))


def apply_overrides(config: zenoh.Config, overrides: Mapping[str, Any]) -> zenoh.Config:
    """Set values by path in a loaded config, e.g. `{"connect/endpoints": [...]}` or
    `{"transport/link/tls/root_ca_certificate": "/etc/skein/ca.pem"}`. Returns `config`."""
    for path, value in overrides.items():
        try:
            config.insert_json5(path, json.dumps(value))
        except zenoh.ZError as error:
            raise CommsConfigError(f"{path}: zenoh refused it: {zenoh_error_text(error)}") from None
    return config


def merge_settings(base: Mapping[str, Any], extra: Mapping[str, Any]) -> dict[str, Any]:
    """`base` with `extra` merged in, nested mappings merged key by key (a deep copy)."""
    merged = copy.deepcopy(dict(base))
    for key, value in extra.items():
        old = merged.get(key)
        if isinstance(old, Mapping) and isinstance(value, Mapping):
            merged[key] = merge_settings(old, value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def free_local_port(host: str = LOOPBACK_HOST) -> int:
    """A TCP port free on `host` right now (bound to port 0, then released)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def as_config(config: zenoh.Config | Mapping[str, Any] | str | os.PathLike[str]) -> zenoh.Config:
    """A zenoh.Config from a Config, a settings mapping or a file path."""
    if isinstance(config, zenoh.Config):
        return config
    if isinstance(config, Mapping):
        return config_from_mapping(config)
    return config_from_file(config)


__all__ = [
    "LOOPBACK_HOST",
    "LOOPBACK_LEASE_MS",
    "CommsConfigError",
    "apply_overrides",
    "as_config",
    "config_from_file",
    "config_from_mapping",
    "free_local_port",
    "loopback_config",
    "loopback_settings",
    "merge_settings",
    "mtls_settings",
    "zenoh_error_text",
]
