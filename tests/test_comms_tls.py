"""TLS, mTLS and access control on loopback, with certificates made for the test by the
openssl command line tool, and the example configs from examples/zenoh/."""

from __future__ import annotations

import asyncio
import shutil
import subprocess
from pathlib import Path
from typing import Any

import pytest

from comms.codec import encode
from comms.config import (
    apply_overrides,
    config_from_file,
    free_local_port,
    loopback_settings,
    merge_settings,
)
from comms.keys import KeyKind
from comms.messages import Assignment, Command
from comms.session import Received, SwarmSession
from tests.test_comms_codec import state
from tests.test_comms_zenoh import eventually, next_item, run, samples

pytestmark = pytest.mark.integration

EXAMPLES = Path(__file__).resolve().parents[1] / "examples" / "zenoh"
NAMES = ("router", "leader", "uav1", "uav2", "intruder")


def _openssl(*args: str) -> None:
    subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=30)


def _make_ca(directory: Path, name: str) -> None:
    _openssl(
        "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(directory / f"{name}.key"), "-out", str(directory / f"{name}.pem"),
        "-days", "2", "-subj", f"/CN={name}",
        "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign",
    )  # fmt: skip


def _make_leaf(directory: Path, ca: str, name: str) -> None:
    key, csr, pem = (directory / f"{name}.{ext}" for ext in ("key", "csr", "pem"))
    ext = directory / f"{name}.ext"
    ext.write_text(
        "basicConstraints=critical,CA:FALSE\n"
        "keyUsage=critical,digitalSignature\n"
        "extendedKeyUsage=serverAuth,clientAuth\n"
        "subjectAltName=DNS:localhost,IP:127.0.0.1\n"
    )
    _openssl(
        "req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
        "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}",
    )  # fmt: skip
    _openssl(
        "x509", "-req", "-in", str(csr), "-CA", str(directory / f"{ca}.pem"),
        "-CAkey", str(directory / f"{ca}.key"), "-CAcreateserial", "-out", str(pem),
        "-days", "2", "-extfile", str(ext),
    )  # fmt: skip


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A swarm CA with a certificate (CN = name) for each of NAMES, and a stranger CA."""
    if shutil.which("openssl") is None:
        pytest.fail("the openssl command line tool is needed to make test certificates")
    directory = tmp_path_factory.mktemp("certs")
    _make_ca(directory, "ca")
    for name in NAMES:
        _make_leaf(directory, "ca", name)
    _make_ca(directory, "stranger-ca")
    _make_leaf(directory, "stranger-ca", "stranger")
    return directory


def _tls(certs: Path, name: str, *, ca: str = "ca", listen: bool) -> dict[str, Any]:
    tls: dict[str, Any] = {"root_ca_certificate": str(certs / f"{ca}.pem")}
    if listen:
        tls |= {
            "listen_certificate": str(certs / f"{name}.pem"),
            "listen_private_key": str(certs / f"{name}.key"),
        }
    return {"transport": {"link": {"tls": tls}}}


def test_tls_loopback_delivers_and_refuses_a_stranger(certs: Path) -> None:
    async def body() -> None:
        port = free_local_port()
        hub_settings = merge_settings(
            loopback_settings(port, hub=True, protocol="tls"), _tls(certs, "router", listen=True)
        )
        peer_settings = merge_settings(
            loopback_settings(port, hub=False, protocol="tls"), _tls(certs, "uav1", listen=True)
        )
        stranger_settings = merge_settings(
            loopback_settings(port, hub=False, protocol="tls"),
            _tls(certs, "stranger", ca="stranger-ca", listen=True),
        )
        with (
            SwarmSession.open(hub_settings, "s") as hub,
            SwarmSession.open(peer_settings, "s") as peer,
            SwarmSession.open(stranger_settings, "s") as stranger,
        ):
            assert await peer.wait_for_peers(1)
            links = hub.zenoh.info.links()
            assert links and all(link.dst.startswith("tls/") for link in links)
            states = hub.subscription(hub.keys.all_uavs(KeyKind.UAV_STATE))
            assert await peer.wait_for_subscribers(peer.keys.uav_state("uav1"))
            stranger.publish(state("uav2"))
            peer.publish(state("uav1"))
            got = await next_item(states)
            assert got.message == state("uav1")
            await asyncio.sleep(0.3)
            assert states.qsize() == 0  # the stranger's certificate chain was refused
            assert stranger.peers() == []
            assert len(hub.peers()) == 1

    run(body)


def _router(certs: Path, port: int) -> SwarmSession:
    config = apply_overrides(
        config_from_file(EXAMPLES / "router-mtls-acl.json5"),
        {
            "listen/endpoints": [f"tls/127.0.0.1:{port}"],
            "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
            "transport/link/tls/listen_certificate": str(certs / "router.pem"),
            "transport/link/tls/listen_private_key": str(certs / "router.key"),
        },
    )
    return SwarmSession.open(config, "demo")


def _client(certs: Path, port: int, name: str) -> SwarmSession:
    config = apply_overrides(
        config_from_file(EXAMPLES / "client-mtls.json5"),
        {
            "connect/endpoints": [f"tls/127.0.0.1:{port}"],
            "transport/link/tls/root_ca_certificate": str(certs / "ca.pem"),
            "transport/link/tls/connect_certificate": str(certs / f"{name}.pem"),
            "transport/link/tls/connect_private_key": str(certs / f"{name}.key"),
        },
    )
    return SwarmSession.open(config, "demo")


def _assignment(uav_id: str, leader_id: str) -> Assignment:
    return Assignment(
        mission_epoch=1,
        leader_id=leader_id,
        uav_id=uav_id,
        command=Command.FLY,
        waypoints=(),
        obstacle_map_version=0,
        stamp_ns=1,
    )


def test_mtls_access_control_of_the_example_router(certs: Path) -> None:
    """The example router config lets each UAV write only its own keys and read only
    what it needs; a certificate with an unknown name gets nothing through."""

    async def body() -> None:
        port = free_local_port()
        with _router(certs, port) as router:
            sessions = {name: _client(certs, port, name) for name in NAMES[1:]}
            try:
                for session in sessions.values():
                    assert await session.wait_for_peers(1)
                assert len(router.zenoh.info.links()) == len(sessions)
                leader, uav1, uav2, intruder = (sessions[n] for n in NAMES[1:])
                leader_token = leader.announce_leader()
                await asyncio.sleep(0.2)

                at_leader: list[Received] = []
                leader.subscribe(leader.keys.all_uavs(KeyKind.UAV_STATE), at_leader.append)
                leader.subscribe(leader.keys.all_assignments(), at_leader.append)
                alive_at_leader = leader.liveliness_events()
                at_uav1: list[Received] = []
                uav1.subscribe(uav1.keys.assignment("uav1"), at_uav1.append)
                alive_at_uav1 = uav1.liveliness_events(pattern=uav1.keys.alive_all())
                at_uav2: list[Received] = []
                uav2.subscribe(uav2.keys.all_uavs(KeyKind.UAV_PLAN), at_uav2.append)
                uav2.subscribe(uav2.keys.assignment("uav1"), at_uav2.append)  # refused
                await asyncio.sleep(0.3)

                # refused: uav1 writing as uav2 or as the leader, and the intruder
                uav1.put_raw(uav1.keys.uav_state("uav2"), encode(state("uav2")))
                uav1.publish(_assignment("uav2", "mallory"))
                uav1.declare_token(uav1.keys.alive_uav("uav2"))
                intruder.publish(state("intruder"))
                intruder.announce_uav("intruder")
                # allowed
                uav1.announce_uav("uav1")
                uav1.publish(state("uav1"))
                uav1.publish(samples("uav1")[1])  # its plan, for uav2
                leader.publish(_assignment("uav1", "leader"))

                await eventually(lambda: any(r.key.endswith("/state") for r in at_leader))
                await eventually(lambda: len(at_uav1) == 1 and len(at_uav2) == 1)
                alive = await next_item(alive_at_leader)
                assert (alive.uav_id, alive.alive) == (None, True)  # its own token
                alive = await next_item(alive_at_leader)
                assert (alive.uav_id, alive.alive) == ("uav1", True)
                seen_by_uav1 = {(await next_item(alive_at_uav1)).key for _ in range(3)}
                assert leader.keys.alive_leader() in seen_by_uav1  # history through the ACL
                await asyncio.sleep(0.5)  # time for anything refused to show up

                states = [r.message for r in at_leader if r.key.endswith("/state")]
                assert states == [state("uav1")]
                assignments = [r.message for r in at_leader if "/assignment/" in r.key]
                assert all(a.leader_id == "leader" for a in assignments)  # no "mallory"
                assert [r.message for r in at_uav1] == [_assignment("uav1", "leader")]
                assert [r.key for r in at_uav2] == [uav2.keys.uav_plan("uav1")]
                assert alive_at_leader.qsize() == 0  # neither uav2's forged token nor the intruder
                assert leader_token is not None
            finally:
                for session in sessions.values():
                    session.close()

    run(body, timeout_s=30.0)
