"""zenoh `access_control` settings for a swarm behind a router, by certificate name.

With mTLS every client presents a certificate; the router matches its common name (CN)
to a subject. The leader (CN `leader_cn`) may do anything under `skein/<swarm>/`. Each
UAV (CN = its UAV id) may only:

- write (put, delete, liveliness token) its own keys: `uav/<id>/*`, `alive/uav/<id>`;
- subscribe to and receive its own assignment and flight order, the leader's obstacle
  map, every UAV's plan and state (deconfliction: a UAV that holds publishes no plan,
  only its state), visit reports (what a restarted leader learns from the agents) and
  obstacle reports, and the swarm's liveliness tokens. Not the others' assignments or statuses.

A monitor (CN `monitor_cn`, e.g. the `skein swarm` display) may read everything and
write nothing. The operator (CN `operator_cn`, `skein ctl`) may read everything and write
only its commands (`operator/command`); only the leader relays them to the UAVs, as flight
orders under `leader/order/<id>`.

zenoh checks a declaration against the rules by inclusion, so subscription patterns
must be exactly as narrow as the rules (a UAV subscribing to `skein/<swarm>/**` is
refused). Put the result under the router's `access_control` key, or use
`examples/zenoh/router-mtls-acl.json5`, which holds this function's output for
`swarm_access_control("demo", ["uav1", "uav2"], operator_cn="operator")`.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from comms.keys import KeyExprError, KeyKind, SwarmKeys, validate_id

_WRITE = ["put", "delete", "liveliness_token"]
_DECLARE = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_RECEIVE = ["put", "delete", "liveliness_token", "reply"]
_ALL = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]


def uav_readable_keys(keys: SwarmKeys, uav_id: str) -> list[str]:
    """Key expressions a UAV may subscribe to and receive."""
    return [
        keys.assignment(uav_id),
        keys.flight_order(uav_id),
        keys.obstacle_map(),
        keys.all_uavs(KeyKind.UAV_PLAN),
        keys.all_uavs(KeyKind.UAV_STATE),
        keys.all_uavs(KeyKind.UAV_VISIT),
        keys.all_uavs(KeyKind.UAV_OBSTACLE),
        keys.alive_all(),
    ]


def uav_writable_keys(keys: SwarmKeys, uav_id: str) -> list[str]:
    """Key expressions a UAV may put on and hold tokens on."""
    return [keys.all_of_uav(uav_id), keys.alive_uav(uav_id)]


def swarm_access_control(
    swarm: str, uav_ids: Iterable[str], *, leader_cn: str = "leader",
    monitor_cn: str | None = None, operator_cn: str | None = None,
) -> dict[str, Any]:
    """The router's `access_control` block for a leader, the given UAVs and optionally
    a read-only monitor and an operator."""
    keys = SwarmKeys(swarm)
    leader_cn = validate_id(leader_cn, "leader certificate name")
    rules: list[dict[str, Any]] = [
        {
            "id": "leader-all",
            "messages": _ALL,
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [keys.everything()],
        },
        {
            # Others' subscriptions reach every UAV so it knows where to send its data.
            "id": "uav-see-interest",
            "messages": _DECLARE,
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [keys.everything()],
        },
    ]
    subjects: list[dict[str, Any]] = [{"id": "leader", "cert_common_names": [leader_cn]}]
    policies: list[dict[str, Any]] = [
        {"id": "leader", "rules": ["leader-all"], "subjects": ["leader"]}
    ]
    if monitor_cn is not None:
        monitor_cn = validate_id(monitor_cn, "monitor certificate name")
        rules += [
            {"id": "monitor-subscribe", "messages": _DECLARE, "flows": ["ingress"],
             "permission": "allow", "key_exprs": [keys.everything()]},
            {"id": "monitor-receive", "messages": _RECEIVE, "flows": ["egress"],
             "permission": "allow", "key_exprs": [keys.everything()]},
        ]
        subjects.append({"id": "monitor", "cert_common_names": [monitor_cn]})
        policies.append({"id": "monitor", "rules": ["monitor-subscribe", "monitor-receive",
                                                    "uav-see-interest"],
                         "subjects": ["monitor"]})
    if operator_cn is not None:
        operator_cn = validate_id(operator_cn, "operator certificate name")
        if operator_cn in (leader_cn, monitor_cn):
            raise KeyExprError(f"operator certificate name {operator_cn!r} is taken")
        rules += [
            {"id": "operator-write", "messages": ["put"], "flows": ["ingress"],
             "permission": "allow", "key_exprs": [keys.operator_command()]},
        ]
        if monitor_cn is None:
            rules += [
                {"id": "monitor-subscribe", "messages": _DECLARE, "flows": ["ingress"],
                 "permission": "allow", "key_exprs": [keys.everything()]},
                {"id": "monitor-receive", "messages": _RECEIVE, "flows": ["egress"],
                 "permission": "allow", "key_exprs": [keys.everything()]},
            ]
        subjects.append({"id": "operator", "cert_common_names": [operator_cn]})
        policies.append({"id": "operator", "rules": ["operator-write", "monitor-subscribe",
                                                     "monitor-receive", "uav-see-interest"],
                         "subjects": ["operator"]})
    for uav_id in uav_ids:
        uav_id = validate_id(uav_id, "uav id")
        if uav_id in (leader_cn, monitor_cn, operator_cn):
            raise KeyExprError(f"uav id {uav_id!r} is also the leader's certificate name")
        readable = uav_readable_keys(keys, uav_id)
        rules += [
            {
                "id": f"{uav_id}-write",
                "messages": _WRITE,
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": uav_writable_keys(keys, uav_id),
            },
            {
                "id": f"{uav_id}-subscribe",
                "messages": _DECLARE,
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": readable,
            },
            {
                "id": f"{uav_id}-receive",
                "messages": _RECEIVE,
                "flows": ["egress"],
                "permission": "allow",
                "key_exprs": readable,
            },
        ]
        subjects.append({"id": f"uav-{uav_id}", "cert_common_names": [uav_id]})
        policies.append(
            {
                "id": f"uav-{uav_id}",
                "rules": [
                    f"{uav_id}-write",
                    f"{uav_id}-subscribe",
                    f"{uav_id}-receive",
                    "uav-see-interest",
                ],
                "subjects": [f"uav-{uav_id}"],
            }
        )
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


__all__ = ["swarm_access_control", "uav_readable_keys", "uav_writable_keys"]
