"""`skein router`: the zenoh library in router mode as a process of its own. Two clients
talk through it (mTLS, the swarm's access control); two routers in a mesh carry a UAV's
state and plan to another UAV under the mesh's access control
(agent.cli.swarm_net_config), and a UAV's certificate still cannot write another UAV's
keys through either router. It refuses an unauthenticated config in one line and says
READY=1 / STOPPING=1 on a systemd notify socket. Real processes, real zenoh (~6 s)."""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from agent.cli.main import main
from agent.cli.swarm_net_config import (
    MeshPlan,
    client_settings,
    mesh_access_control,
    router_cn,
    router_settings,
    write_json5,
    write_mesh_certs,
)
from comms.acl import swarm_access_control
from comms.certs import SwarmCerts
from comms.codec import encode
from comms.config import free_local_port
from comms.keys import KeyKind
from comms.messages import UavState
from comms.session import Received, SwarmSession
from tests.test_comms_zenoh import eventually, run, samples
from tests.test_security_live import holding

pytestmark = pytest.mark.integration

SWARM = "demo"
UAVS = ("uav1", "uav2")


@pytest.fixture(scope="module")
def mesh(tmp_path_factory: pytest.TempPathFactory) -> tuple[SwarmCerts, MeshPlan, Path]:
    """Two routers on loopback, "a" (uav1's) and "b" (uav2's; connects to a)."""
    directory = tmp_path_factory.mktemp("mesh")
    plan = MeshPlan(("a", "b"), {"a": "127.0.0.1", "b": "127.0.0.1"},
                    {"a": free_local_port(), "b": free_local_port()})
    certs = write_mesh_certs(directory / "tls", SWARM, UAVS, plan.addresses)
    acl = mesh_access_control(SWARM, UAVS, [router_cn(h) for h in plan.hosts])
    for host in plan.hosts:
        write_json5(directory / f"router-{host}.json5",
                    router_settings(certs, plan, host, acl))
    return certs, plan, directory


@pytest.fixture(scope="module")
def mesh_without_router_subject(mesh: tuple[SwarmCerts, MeshPlan, Path]
                                ) -> tuple[MeshPlan, Path]:
    """The same two routers (other ports) on comms.acl's swarm rules alone."""
    certs, plan, directory = mesh
    other = MeshPlan(plan.hosts, plan.addresses,
                     {"a": free_local_port(), "b": free_local_port()})
    for host in other.hosts:
        write_json5(directory / f"plain-router-{host}.json5",
                    router_settings(certs, other, host, swarm_access_control(SWARM, UAVS)))
    return other, directory


@contextmanager
def router_process(config: Path, env: Mapping[str, str] | None = None
                   ) -> Iterator[subprocess.Popen[str]]:
    process = subprocess.Popen(
        [sys.executable, "-m", "agent.cli", "router", "--config", str(config)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, **(env or {})})
    try:
        assert process.stdout is not None
        line = process.stdout.readline()
        assert " up (" in line, line
        yield process
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            try:
                process.wait(10)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if process.stdout is not None:
            process.stdout.close()


def client(certs: SwarmCerts, plan: MeshPlan, host: str, name: str) -> SwarmSession:
    return SwarmSession.open(client_settings(certs, name, plan.endpoint(host)), SWARM)


def test_router_refuses_an_unauthenticated_config_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    plain = write_json5(tmp_path / "plain.json5",
                        {"mode": "router", "listen": {"endpoints": ["tcp/127.0.0.1:0"]}})
    assert main(["router", "--config", str(plain)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not authenticated" in err and "--insecure" in err
    assert main(["router", "--config", str(tmp_path / "missing.json5")]) == 2
    assert "no such zenoh config file" in capsys.readouterr().err


def test_two_clients_talk_through_a_router_process_that_tells_systemd(
        mesh: tuple[SwarmCerts, MeshPlan, Path], tmp_path: Path) -> None:
    certs, plan, directory = mesh
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(10.0)
    with notify, router_process(directory / "router-a.json5",
                                {"NOTIFY_SOCKET": str(tmp_path / "notify")}) as process:
        assert b"READY=1" in notify.recv(4096)

        async def body() -> None:
            leader, uav1 = (client(certs, plan, "a", n) for n in ("leader", "uav1"))
            try:
                got: list[Received] = []
                leader.subscribe(leader.keys.all_uavs(KeyKind.UAV_STATE), got.append)
                assert await uav1.wait_for_subscribers(uav1.keys.uav_state("uav1"))
                await _until(lambda: got, lambda: uav1.publish(holding("uav1",
                                                                       time.time_ns())))
                assert {r.key for r in got} == {leader.keys.uav_state("uav1")}
            finally:
                leader.close()
                uav1.close()

        run(body, timeout_s=30.0)
        process.send_signal(signal.SIGTERM)
        assert process.wait(10) == 0
        assert b"STOPPING=1" in notify.recv(4096)


async def _until(done: Any, act: Any, timeout_s: float = 10.0) -> None:
    """Call `act()` every 0.1 s until `done()` is true."""
    deadline = time.monotonic() + timeout_s
    while not done():
        assert time.monotonic() < deadline, "condition not met in time"
        act()
        await asyncio.sleep(0.1)


def test_uav_to_uav_through_two_routers_under_the_acl(
        mesh: tuple[SwarmCerts, MeshPlan, Path]) -> None:
    """uav1 (on router a) -> router a -> router b -> uav2 (on router b): its state and
    plan arrive. uav1's certificate writing uav2's state, through its own router or
    through b directly, is refused; its own state through b passes."""
    certs, plan, directory = mesh
    with router_process(directory / "router-a.json5"), \
            router_process(directory / "router-b.json5"):

        async def body() -> None:
            uav1 = client(certs, plan, "a", "uav1")
            uav2 = client(certs, plan, "b", "uav2")
            uav1_at_b = client(certs, plan, "b", "uav1")
            try:
                got: list[Received] = []
                for kind in (KeyKind.UAV_STATE, KeyKind.UAV_PLAN):
                    uav2.subscribe(uav2.keys.all_uavs(kind), got.append)
                assert await uav1.wait_for_subscribers(uav1.keys.uav_state("uav1"),
                                                       timeout_s=10.0)
                plan_message = samples("uav1")[1]

                def send() -> None:
                    now = time.time_ns()
                    uav1.publish(holding("uav1", now))
                    uav1.publish(plan_message)
                    forged = encode(holding("uav2", now))
                    uav1.put_raw(uav1.keys.uav_state("uav2"), forged)
                    uav1_at_b.put_raw(uav1.keys.uav_state("uav2"), forged)

                await _until(lambda: {r.key.rsplit("/", 1)[1] for r in got} >=
                             {"state", "plan"}, send)
                for _ in range(5):
                    send()
                    await asyncio.sleep(0.1)
                uav1_at_b.publish(holding("uav1", time.time_ns() + 1))
                await eventually(lambda: sum(isinstance(r.message, UavState) for r in got)
                                 >= 7)
                await asyncio.sleep(0.3)
                states = [r.message for r in got if isinstance(r.message, UavState)]
                assert {s.uav_id for s in states} == {"uav1"}
                assert {r.key for r in got} == {uav2.keys.uav_state("uav1"),
                                                uav2.keys.uav_plan("uav1")}
            finally:
                for session in (uav1, uav2, uav1_at_b):
                    session.close()

        run(body, timeout_s=40.0)


def connections_to(port: int) -> int:
    """Established TCP connections to a local port (`ss`, iproute2)."""
    done = subprocess.run(["ss", "-tnH", "state", "established", f"( sport = :{port} )"],
                          capture_output=True, text=True, check=True)
    return len(done.stdout.splitlines())


def test_without_the_routers_subject_nothing_crosses_between_routers(
        mesh: tuple[SwarmCerts, MeshPlan, Path],
        mesh_without_router_subject: tuple[MeshPlan, Path]) -> None:
    """Why the mesh's ACL has a subject for the routers' certificates: zenoh's access
    control applies to router-to-router links too, and by default it denies."""
    certs = mesh[0]
    plan, directory = mesh_without_router_subject
    with router_process(directory / "plain-router-a.json5"), \
            router_process(directory / "plain-router-b.json5"):

        async def body() -> None:
            uav1 = client(certs, plan, "a", "uav1")
            uav2 = client(certs, plan, "b", "uav2")
            uav2_at_a = client(certs, plan, "a", "uav2")
            try:
                got: list[Received] = []
                uav2.subscribe(uav2.keys.all_uavs(KeyKind.UAV_STATE), got.append)
                on_a: list[Received] = []
                uav2_at_a.subscribe(uav2.keys.all_uavs(KeyKind.UAV_STATE), on_a.append)
                await _until(lambda: on_a, lambda: uav1.publish(holding("uav1",
                                                                        time.time_ns())))
                for _ in range(20):  # the same router passes it on: the other does not
                    uav1.publish(holding("uav1", time.time_ns()))
                    await asyncio.sleep(0.1)
                assert len(on_a) > 10 and got == []
                # and not for want of a link: router b is connected to a (with the 2 clients)
                assert connections_to(plan.port("a")) >= 3
            finally:
                for session in (uav1, uav2, uav2_at_a):
                    session.close()

        run(body, timeout_s=40.0)
