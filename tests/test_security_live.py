"""mTLS and the swarm's access control over real zenoh on loopback, with certificates made
by `skein certs` (comms.certs): every agent reads its peers' states, visits, plans and
obstacle reports (deconfliction keeps a holding UAV), and no UAV can write another's
keys or the leader's. Also: `skein leader` / `skein agent` refuse an unauthenticated
config in one line."""

from __future__ import annotations

import asyncio
import contextlib
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from agent.cli.main import main
from agent.peers import PeerTable
from comms.acl import swarm_access_control
from comms.certs import SwarmCerts, common_name, write_swarm_certs
from comms.codec import encode
from comms.config import config_from_mapping, free_local_port, merge_settings, mtls_settings
from comms.keys import KeyKind
from comms.messages import (
    AgentMode,
    Assignment,
    BoxGeometry,
    Command,
    ObstacleDiscovered,
    UavState,
    WaypointVisited,
)
from comms.security import authentication_problem
from comms.session import Received, SwarmSession
from tests.test_comms_zenoh import eventually, run, samples

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
UAVS = ("uav1", "uav2")


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> SwarmCerts:
    return write_swarm_certs(tmp_path_factory.mktemp("tls"), "demo", [*UAVS, "intruder"])


def router(certs: SwarmCerts, port: int) -> SwarmSession:
    settings = mtls_settings(certs.ca, certs.certificate("router"), certs.key("router"),
                             mode="router", listen=[f"tls/127.0.0.1:{port}"])
    acl = swarm_access_control("demo", UAVS)
    return SwarmSession.open(merge_settings(settings, {"access_control": acl}), "demo")


def client(certs: SwarmCerts, port: int, name: str) -> SwarmSession:
    settings = mtls_settings(certs.ca, certs.certificate(name), certs.key(name),
                             connect=[f"tls/127.0.0.1:{port}"])
    assert authentication_problem(config_from_mapping(settings)) is None
    return SwarmSession.open(settings, "demo")


def holding(uav: str, t_ns: int, position: tuple[float, float] = (10.0, 0.0)) -> UavState:
    return UavState(uav_id=uav, stamp_ns=t_ns, mission_epoch=1, mode=AgentMode.HOLDING,
                    position_enu_m=position, velocity_enu_m_s=(0.0, 0.0),
                    next_waypoint_index=0, next_waypoint_id=None, visited_waypoint_ids=())


def test_certificates_carry_the_names_the_acl_grants_by(certs: SwarmCerts) -> None:
    from cryptography import x509

    for name in (*UAVS, "leader", "router"):
        cert = x509.load_pem_x509_certificate(certs.certificate(name).read_bytes())
        assert common_name(cert) == name
        assert certs.key(name).stat().st_mode & 0o077 == 0
    ca = x509.load_pem_x509_certificate(certs.ca.read_bytes())
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca


def test_agents_read_their_peers_and_deconflict_a_holding_one_under_the_acl(
        certs: SwarmCerts) -> None:
    """uav2 hears uav1's state, plan, visit and obstacle report; uav1 holds (states only,
    no plan) for longer than the peer table's 3 s: it stays in uav2's deconfliction."""

    async def body() -> None:
        port = free_local_port()
        with router(certs, port):
            uav1, uav2 = client(certs, port, "uav1"), client(certs, port, "uav2")
            try:
                got: list[Received] = []
                table = PeerTable("uav2", 2, stale_s=3.0)

                def on_message(rx: Received) -> None:
                    got.append(rx)
                    if isinstance(rx.message, UavState):
                        table.add_state(rx.message, time.time())

                for kind in (KeyKind.UAV_STATE, KeyKind.UAV_PLAN, KeyKind.UAV_VISIT,
                             KeyKind.UAV_OBSTACLE):
                    uav2.subscribe(uav2.keys.all_uavs(kind), on_message)
                assert await uav1.wait_for_subscribers(uav1.keys.uav_state("uav1"))
                uav1.publish(samples("uav1")[1])  # a plan
                uav1.publish(WaypointVisited(uav_id="uav1", waypoint_id="w1", mission_epoch=1,
                                             stamp_ns=time.time_ns(), position_enu_m=(1.0, 2.0)))
                uav1.publish(ObstacleDiscovered(
                    reporter_id="uav1", obstacle_id="o1", obstacle_map_version=0,
                    stamp_ns=time.time_ns(),
                    geometry=BoxGeometry(min_enu_m=(0.0, 0.0), max_enu_m=(1.0, 1.0))))
                t_end = time.monotonic() + 4.0
                while time.monotonic() < t_end:  # holding: states at 10 Hz, no plan
                    uav1.publish(holding("uav1", time.time_ns()))
                    await asyncio.sleep(0.1)
                kinds = {rx.key.rsplit("/", 1)[1] for rx in got}
                assert kinds == {"state", "plan", "visit", "obstacle"}
                now = time.time()
                others = table.other_plans(now, 0.5, 10, now)
                assert [o.id for o in others] == ["uav1"]
                assert others[0].positions[0].tolist() == [10.0, 0.0]
            finally:
                uav1.close()
                uav2.close()

    run(body, timeout_s=30.0)


def test_a_uav_cannot_write_another_uavs_keys_or_the_leaders(certs: SwarmCerts) -> None:
    async def body() -> None:
        port = free_local_port()
        with router(certs, port):
            sessions = {n: client(certs, port, n) for n in ("leader", *UAVS, "intruder")}
            try:
                leader, uav1, uav2, intruder = sessions.values()
                at_leader: list[Received] = []
                for kind in (KeyKind.UAV_STATE, KeyKind.UAV_VISIT, KeyKind.UAV_OBSTACLE):
                    leader.subscribe(leader.keys.all_uavs(kind), at_leader.append)
                at_uav2: list[Received] = []
                uav2.subscribe(uav2.keys.assignment("uav2"), at_uav2.append)
                uav2.subscribe(uav2.keys.obstacle_map(), at_uav2.append)
                uav2.subscribe(uav2.keys.all_uavs(KeyKind.UAV_PLAN), at_uav2.append)
                uav2.subscribe(uav2.keys.all_uavs(KeyKind.UAV_STATE), at_uav2.append)
                assert await leader.wait_for_peers(1) and await uav1.wait_for_peers(1)
                await asyncio.sleep(0.5)
                forged = Assignment(mission_epoch=9, leader_id="leader", uav_id="uav2",
                                    command=Command.LAND, waypoints=(),
                                    obstacle_map_version=0, stamp_ns=time.time_ns())
                # refused by the router: uav1 as uav2, as the leader; the intruder (a
                # certificate of the swarm's CA, but no name the ACL knows)
                for _ in range(3):
                    uav1.put_raw(uav1.keys.uav_state("uav2"),
                                 encode(holding("uav2", time.time_ns())))
                    uav1.publish(forged)
                    uav1.publish(ObstacleDiscovered(
                        reporter_id="leader", obstacle_id="fake", obstacle_map_version=1,
                        stamp_ns=time.time_ns(),
                        geometry=BoxGeometry(min_enu_m=(0.0, 0.0), max_enu_m=(1.0, 1.0))),
                        key=uav1.keys.obstacle_map())
                    intruder.publish(holding("intruder", time.time_ns()))
                    # allowed: its own state
                    uav1.publish(holding("uav1", time.time_ns()))
                    leader.publish(Assignment(
                        mission_epoch=1, leader_id="leader", uav_id="uav2",
                        command=Command.FLY, waypoints=(), obstacle_map_version=0,
                        stamp_ns=time.time_ns()))
                    await asyncio.sleep(0.1)
                await eventually(lambda: any(isinstance(r.message, Assignment)
                                             for r in at_uav2))
                await asyncio.sleep(0.5)
                assert {r.message.uav_id for r in at_leader  # type: ignore[attr-defined]
                        if isinstance(r.message, UavState)} == {"uav1"}
                assignments = [r.message for r in at_uav2 if isinstance(r.message, Assignment)]
                assert assignments and all(a.mission_epoch == 1 for a in assignments)
                assert not any(isinstance(r.message, ObstacleDiscovered) for r in at_uav2)
                states = {r.key for r in at_uav2 if isinstance(r.message, UavState)}
                assert states == {uav2.keys.uav_state("uav1")}
            finally:
                for session in sessions.values():
                    session.close()

    run(body, timeout_s=30.0)


def test_leader_and_agent_refuse_an_unauthenticated_config(tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    scenario = REPO / "examples" / "paper-2d.yaml"
    assert main(["leader", str(scenario)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not authenticated" in err and "--insecure" in err
    config = tmp_path / "agent.yaml"
    config.write_text(yaml.safe_dump({
        "uav_id": "uav1", "scenario": str(scenario), "mavlink_url": "udpin://127.0.0.1:1",
        "zenoh": str(REPO / "examples" / "zenoh" / "client-tls.json5"), "swarm": "s"}))
    assert main(["agent", "--config", str(config)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "without mutual authentication" in err


def test_skein_certs_writes_a_ca_and_one_certificate_per_name(tmp_path: Path) -> None:
    out = tmp_path / "tls"
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "certs", str(out), "--scenario",
                           str(REPO / "examples" / "paper-2d.yaml"), "--router-host",
                           "192.0.2.10"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.stem for p in out.glob("*.pem"))
    assert names == ["ca", "leader", "operator", "router", "uav1", "uav2", "uav3", "uav4"]
    again = subprocess.run([sys.executable, "-m", "agent.cli", "certs", str(out), "--uav", "x"],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "exists" in again.stderr


def test_the_zenoh_configs_of_skein_certs_fly_over_mtls_and_the_acl(tmp_path: Path) -> None:
    """`skein certs --connect/--listen` writes the router's config (mTLS + ACL) and each
    client's: loaded from those files, uav1 reaches the leader and may not pose as uav2."""
    port = free_local_port()
    endpoint = f"tls/127.0.0.1:{port}"
    out = tmp_path / "tls"
    assert main(["certs", str(out), "--uav", "uav1", "--uav", "uav2", "--swarm", "demo",
                 "--connect", endpoint, "--listen", endpoint]) == 0

    async def body() -> None:
        with SwarmSession.open(out / "zenoh-router.json5", "demo"):
            leader = SwarmSession.open(out / "zenoh-leader.json5", "demo")
            uav1 = SwarmSession.open(out / "zenoh-uav1.json5", "demo")
            try:
                got: list[Received] = []
                leader.subscribe(leader.keys.all_uavs(KeyKind.UAV_STATE), got.append)
                assert await uav1.wait_for_subscribers(uav1.keys.uav_state("uav1"))
                for _ in range(3):
                    uav1.publish(holding("uav1", time.time_ns()))
                    uav1.put_raw(uav1.keys.uav_state("uav2"),
                                 encode(holding("uav2", time.time_ns())))
                    await asyncio.sleep(0.1)
                await eventually(lambda: len(got) >= 3)
                await asyncio.sleep(0.3)
                assert {r.key for r in got} == {leader.keys.uav_state("uav1")}
            finally:
                uav1.close()
                leader.close()

    run(body, timeout_s=30.0)


def test_a_leader_alone_on_the_network_says_so(certs: SwarmCerts) -> None:
    """A session whose authentication failed opens without an error and with no peer:
    the leader tells (here: a peer alone on its port)."""
    from agent.leader import LeaderSettings
    from agent.leader_runtime import run_leader
    from tests.test_leader import SCENARIO

    lines: list[str] = []

    async def body() -> None:
        settings = mtls_settings(certs.ca, certs.certificate("leader"), certs.key("leader"),
                                 mode="peer", listen=[f"tls/127.0.0.1:{free_local_port()}"])
        with SwarmSession.open(settings, "demo") as session:
            task = asyncio.create_task(run_leader(SCENARIO, session, LeaderSettings(),
                                                  log=lines.append, alone_warning_s=0.3))
            await eventually(lambda: any("no zenoh peer" in line for line in lines))
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task

    run(body, timeout_s=20.0)
    assert sum("no zenoh peer" in line for line in lines) == 1
