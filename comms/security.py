"""Is a zenoh configuration authenticated? `skein leader` and `skein agent` refuse to
start on one that is not, unless `--insecure` is given.

Authenticated means: every endpoint it listens on or connects to is TLS (`tls/` or
`quic/`; no plain `tcp/`, `udp/`, `ws/`, nor zenoh's default of listening on plain TCP
in peer mode), and peers prove who they are: mutual TLS (`enable_mtls` with a root CA
and a certificate and key) or a user and password (`transport/auth/usrpwd`). With
mTLS, the router's access control (comms.acl) then decides by certificate name who
may write and read what.
"""

from __future__ import annotations

import json
from typing import Any

import zenoh

SECURE_PROTOCOLS = ("tls/", "quic/")


def _json(config: zenoh.Config, key: str) -> Any:
    try:
        return json.loads(config.get_json(key))
    except (zenoh.ZError, ValueError):
        return None


def _endpoints(value: Any, mode: str) -> list[str]:
    """Endpoints as zenoh reads them: a list, or per mode (`{"peer": [...], ...}`)."""
    if isinstance(value, dict):
        value = value.get(mode, [])
    return [str(e) for e in value] if isinstance(value, list) else []


def authentication_problem(config: zenoh.Config) -> str | None:
    """Why `config` is not authenticated (one phrase), or None if it is."""
    mode = _json(config, "mode") or "peer"
    endpoints = _endpoints(_json(config, "listen/endpoints"), mode) + \
        _endpoints(_json(config, "connect/endpoints"), mode)
    if not endpoints:
        return "no endpoints"
    plain = [e for e in endpoints if not e.startswith(SECURE_PROTOCOLS)]
    if plain:
        return f"plain endpoint {plain[0]} (not tls/ or quic/)"
    tls = _json(config, "transport/link/tls") or {}
    has_pair = bool(tls.get("connect_certificate") and tls.get("connect_private_key")) or \
        bool(tls.get("listen_certificate") and tls.get("listen_private_key"))
    mtls = bool(tls.get("enable_mtls")) and bool(tls.get("root_ca_certificate")) and has_pair
    usrpwd = _json(config, "transport/auth/usrpwd") or {}
    password = bool(usrpwd.get("user") and usrpwd.get("password")) or \
        bool(usrpwd.get("dictionary_file"))
    if not (mtls or password):
        return "TLS without mutual authentication (no enable_mtls with a certificate, " \
               "no user/password)"
    return None


def insecure_text(what: str, problem: str) -> str:
    """The one line a command prints when it refuses (or, with --insecure, accepts) it."""
    return f"{what} is not authenticated: {problem}; use mTLS (skein certs, " \
           f"examples/zenoh/client-mtls.json5) or pass --insecure"


__all__ = ["SECURE_PROTOCOLS", "authentication_problem", "insecure_text"]
