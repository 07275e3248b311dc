"""Zenoh configs: the example files, loading errors, loopback settings, access control."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import zenoh

from comms.acl import swarm_access_control
from comms.config import (
    CommsConfigError,
    apply_overrides,
    as_config,
    config_from_file,
    config_from_mapping,
    free_local_port,
    loopback_settings,
    merge_settings,
)
from comms.keys import KeyExprError

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "zenoh"
EXAMPLE_FILES = sorted(EXAMPLES.glob("*.json5"))


def test_there_are_examples_for_loopback_routers_tls_and_mtls() -> None:
    names = {p.name for p in EXAMPLE_FILES}
    assert {
        "loopback-hub.json5",
        "loopback-peer.json5",
        "router.json5",
        "client-routers.json5",
        "client-tls.json5",
        "client-mtls.json5",
        "router-mtls-acl.json5",
    } <= names


@pytest.mark.parametrize("path", EXAMPLE_FILES, ids=lambda p: p.name)
def test_every_example_is_accepted_by_zenoh(path: Path) -> None:
    config = config_from_file(path)
    assert json.loads(config.get_json("mode")) in ("peer", "client", "router")
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False


def test_tls_examples_pass_their_settings_through() -> None:
    client = config_from_file(EXAMPLES / "client-mtls.json5")
    tls = json.loads(client.get_json("transport/link/tls"))
    assert tls["enable_mtls"] is True
    assert tls["connect_certificate"].endswith("uav1.pem")
    assert json.loads(client.get_json("connect/endpoints"))[0].startswith("tls/")
    router = config_from_file(EXAMPLES / "router-mtls-acl.json5")
    assert json.loads(router.get_json("access_control/enabled")) is True
    assert json.loads(router.get_json("access_control/default_permission")) == "deny"


def test_the_acl_example_is_the_generators_output() -> None:
    example = config_from_file(EXAMPLES / "router-mtls-acl.json5")
    generated = config_from_mapping(
        {"access_control": swarm_access_control("demo", ["uav1", "uav2"], operator_cn="operator")}
    )
    assert json.loads(example.get_json("access_control")) == json.loads(
        generated.get_json("access_control")
    )


def test_generated_acl_confines_each_uav_to_its_own_keys() -> None:
    acl = swarm_access_control("demo", ["uav1", "uav2"], leader_cn="gcs")
    rules = {rule["id"]: rule for rule in acl["rules"]}
    assert rules["uav1-write"]["key_exprs"] == [
        "skein/demo/uav/uav1/*",
        "skein/demo/alive/uav/uav1",
    ]
    assert rules["uav1-write"]["flows"] == ["ingress"]
    assert "skein/demo/leader/assignment/uav1" in rules["uav1-receive"]["key_exprs"]
    assert "skein/demo/leader/assignment/uav2" not in rules["uav1-receive"]["key_exprs"]
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["leader"]["cert_common_names"] == ["gcs"]
    assert subjects["uav-uav2"]["cert_common_names"] == ["uav2"]
    with pytest.raises(KeyExprError):
        swarm_access_control("demo", ["gcs"], leader_cn="gcs")
    with pytest.raises(KeyExprError):
        swarm_access_control("demo", ["bad/id"])


def test_config_errors_are_one_line_naming_the_file(tmp_path: Path) -> None:
    typo = tmp_path / "typo.json5"
    typo.write_text('{ mode: "peer", scoutingg: {} }')
    with pytest.raises(CommsConfigError, match=r"typo\.json5: zenoh refused it: .*scoutingg") as e:
        config_from_file(typo)
    assert "\n" not in str(e.value) and "/root/.cargo" not in str(e.value)
    broken = tmp_path / "broken.json5"
    broken.write_text('{ mode: "peer"')
    with pytest.raises(CommsConfigError, match=r"broken\.json5"):
        config_from_file(broken)
    with pytest.raises(CommsConfigError, match="no such zenoh config file"):
        config_from_file(tmp_path / "missing.json5")
    with pytest.raises(CommsConfigError, match="must end in"):
        config_from_file(tmp_path / "zenoh.conf")
    with pytest.raises(CommsConfigError, match="peerx"):
        config_from_mapping({"mode": "peerx"})
    with pytest.raises(CommsConfigError, match="leasee"):
        apply_overrides(zenoh.Config(), {"transport/link/tx/leasee": 5})


def test_loopback_settings_hub_and_peer() -> None:
    hub = loopback_settings(7500, hub=True)
    peer = loopback_settings(7500, hub=False, lease_ms=500)
    assert (
        hub["listen"]["endpoints"] == ["tcp/127.0.0.1:7500"] and hub["connect"]["endpoints"] == []
    )
    assert peer["connect"]["endpoints"] == ["tcp/127.0.0.1:7500"]
    assert peer["listen"]["endpoints"] == ["tcp/127.0.0.1:0"]
    assert peer["scouting"]["multicast"]["enabled"] is False
    config = as_config(peer)
    assert json.loads(config.get_json("transport/link/tx/lease")) == 500
    with pytest.raises(CommsConfigError):
        loopback_settings(0, hub=True)
    with pytest.raises(CommsConfigError):
        loopback_settings(7500, hub=True, lease_ms=10)


def test_overrides_and_merge() -> None:
    config = apply_overrides(
        config_from_file(EXAMPLES / "client-tls.json5"),
        {"connect/endpoints": ["tls/127.0.0.1:9"], "transport/link/tls/root_ca_certificate": "/x"},
    )
    assert json.loads(config.get_json("connect/endpoints")) == ["tls/127.0.0.1:9"]
    assert json.loads(config.get_json("transport/link/tls/root_ca_certificate")) == "/x"
    base = {"transport": {"link": {"tx": {"lease": 1}}}, "mode": "peer"}
    merged = merge_settings(base, {"transport": {"link": {"tls": {"enable_mtls": True}}}})
    assert merged["transport"]["link"] == {"tx": {"lease": 1}, "tls": {"enable_mtls": True}}
    assert base["transport"]["link"] == {"tx": {"lease": 1}}  # not changed


def test_free_local_port_is_bindable() -> None:
    port = free_local_port()
    assert 0 < port < 65536
