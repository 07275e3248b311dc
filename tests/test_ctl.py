"""`skein ctl` with real processes: a zenoh router with mTLS and the swarm's access
control (as `skein swarm` makes it), `skein leader` as a process, and scripted agents on
their own certificates that apply the leader's flight orders as the lifecycle says (they
report the order_seq they applied; they do not fly). Checked: go / pause / abort relayed
as orders and acknowledged (accepted, then applied); a command written with a UAV's
certificate is dropped by the ACL (no answer); a forged command (an unknown operator id,
a replayed command_id, a stamp in the future) refused, acked and counted; the leader
exits with its abort code, its journal holding the operator's commands."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from agent.cli.cmd_leader import EXIT_ABORTED
from comms.acl import swarm_access_control
from comms.certs import OPERATOR_CN, SwarmCerts, write_swarm_certs
from comms.config import free_local_port, merge_settings, mtls_settings
from comms.messages import (
    AckResult,
    AgentMode,
    Assignment,
    CommandAck,
    ControlAction,
    FlightOrder,
    FlightPhase,
    OperatorCommand,
    UavState,
)
from comms.session import Received, SwarmSession
from tests.test_leader import SMALL

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[1]
SWARM = "ctl"
UAVS = tuple(str(v["id"]) for v in SMALL["vehicles"])  # type: ignore[attr-defined, index]
MODE_OF = {FlightPhase.WAIT: AgentMode.READY, FlightPhase.FLY: AgentMode.HOLDING,
           FlightPhase.PAUSE: AgentMode.PAUSED, FlightPhase.RTL: AgentMode.RETURNING,
           FlightPhase.LAND: AgentMode.LANDING}


class OrderedAgent:
    """A scripted agent of the lifecycle: READY on the ground, applies an order whose
    order_seq is above the last it applied, reports it in its state at 10 Hz."""

    def __init__(self, config: Path, uav_id: str, start: tuple[float, ...]) -> None:
        self.session = SwarmSession.open(config, SWARM)
        self.uav_id = uav_id
        self.start = start
        self.epoch = 0
        self.order_seq = 0
        self.phase = FlightPhase.WAIT
        self.orders: list[FlightOrder] = []

    def on_order(self, received: Received) -> None:
        order = received.message
        if isinstance(order, FlightOrder) and order.leader_id == "leader":
            self.orders.append(order)
            if order.order_seq > self.order_seq:
                self.order_seq = order.order_seq
                self.phase = order.phase

    def on_assignment(self, received: Received) -> None:
        a = received.message
        if isinstance(a, Assignment) and a.mission_epoch > self.epoch:
            self.epoch = a.mission_epoch

    async def run(self) -> None:
        keys = self.session.keys
        self.session.announce_uav(self.uav_id)
        self.session.subscribe(keys.flight_order(self.uav_id), self.on_order)
        self.session.subscribe(keys.assignment(self.uav_id), self.on_assignment)
        while True:
            self.session.publish(UavState(
                uav_id=self.uav_id, stamp_ns=time.time_ns(), mission_epoch=self.epoch,
                mode=MODE_OF[self.phase], position_enu_m=self.start,
                velocity_enu_m_s=(0.0, 0.0), next_waypoint_index=0, next_waypoint_id=None,
                visited_waypoint_ids=(), order_seq=self.order_seq))
            await asyncio.sleep(0.1)


def client_config(certs: SwarmCerts, name: str, port: int, out: Path) -> Path:
    settings = mtls_settings(certs.ca, certs.certificate(name).resolve(),
                             certs.key(name).resolve(), connect=[f"tls/127.0.0.1:{port}"])
    path = out / f"zenoh-{name}.json5"
    path.write_text(json.dumps(settings, indent=1))
    return path


async def ctl(config: Path, *args: str, wait_s: float = 15.0) -> tuple[int, str]:
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "agent.cli", "ctl", "--zenoh", str(config), "--swarm", SWARM,
        "--wait", f"{wait_s:g}", *args, cwd=REPO, stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT)
    out, _ = await process.communicate()
    assert process.returncode is not None
    return process.returncode, out.decode()


async def until(check: Any, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not check():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.05)


def test_ctl_commands_the_swarm_through_the_leader_under_mtls_and_the_acl(
        tmp_path: Path) -> None:
    certs = write_swarm_certs(tmp_path / "tls", SWARM, UAVS)
    port = free_local_port()
    router = SwarmSession.open(merge_settings(
        mtls_settings(certs.ca, certs.certificate("router"), certs.key("router"),
                      mode="router", listen=[f"tls/127.0.0.1:{port}"]),
        {"access_control": swarm_access_control(SWARM, UAVS, operator_cn=OPERATOR_CN)}),
        SWARM)
    configs = {n: client_config(certs, n, port, tmp_path) for n in (*UAVS, "leader",
                                                                    OPERATOR_CN)}
    scenario = tmp_path / "small.yaml"
    scenario.write_text(yaml.safe_dump(SMALL))
    summary = tmp_path / "leader.json"
    journal = tmp_path / "journal.jsonl"

    async def body() -> None:
        agents = {u: OrderedAgent(configs[u], u, (0.0, 30.0 * i)) for i, u in enumerate(UAVS)}
        tasks = [asyncio.create_task(a.run()) for a in agents.values()]
        operator = SwarmSession.open(configs[OPERATOR_CN], SWARM)
        acks: list[CommandAck] = []
        operator.subscribe(operator.keys.command_ack(),
                           lambda r: acks.append(r.message)  # type: ignore[arg-type]
                           if isinstance(r.message, CommandAck) else None)
        log = (tmp_path / "leader.log").open("wb")
        leader = await asyncio.create_subprocess_exec(
            sys.executable, "-m", "agent.cli", "leader", str(scenario), "--zenoh",
            str(configs["leader"]), "--swarm", SWARM, "--summary", str(summary),
            "--journal", str(journal), "--fleet-timeout", "30", cwd=REPO, stdout=log,
            stderr=subprocess.STDOUT)
        try:
            await until(lambda: all(a.epoch >= 1 for a in agents.values()), 30,
                        "the first assignment")
            await until(lambda: all(a.orders for a in agents.values()), 5, "orders")
            assert all(a.phase is FlightPhase.WAIT and a.order_seq == 0
                       for a in agents.values()), "nothing flies before go"

            t0 = time.monotonic()
            code, out = await ctl(configs[OPERATOR_CN], "go")
            go_s = time.monotonic() - t0
            assert code == 0, out
            assert "accepted: go" in out and "applied: go" in out, out
            assert all(a.phase is FlightPhase.FLY for a in agents.values())

            code, out = await ctl(configs[OPERATOR_CN], "pause", "u2")
            assert code == 0 and "applied: pause u2 (command" in out, out
            assert agents["u2"].phase is FlightPhase.PAUSE
            assert agents["u1"].phase is FlightPhase.FLY

            # a UAV's certificate may not write the operator's key: the router drops it
            code, out = await ctl(configs["u1"], "abort", wait_s=3.0)
            assert code == 1 and "not acknowledged by any leader" in out, out
            assert all(a.phase is not FlightPhase.RTL for a in agents.values())

            code, out = await ctl(configs[OPERATOR_CN], "--operator-id", "mallory", "abort")
            assert code == 1 and "refused: abort" in out and "unknown_operator" in out, out

            replay = OperatorCommand(operator_id="operator", command_id=1,
                                     action=ControlAction.ABORT, stamp_ns=time.time_ns())
            operator.publish(replay)
            await until(lambda: any(a.command_id == 1 for a in acks), 5, "the replay's ack")
            refusal = next(a for a in acks if a.command_id == 1)
            assert refusal.result is AckResult.REFUSED and "command_replay" in refusal.detail
            future = OperatorCommand(operator_id="operator", command_id=time.time_ns(),
                                     action=ControlAction.ABORT,
                                     stamp_ns=time.time_ns() + 3600 * 10**9)
            operator.publish(future)
            await until(lambda: any(a.command_id == future.command_id for a in acks), 5,
                        "the future command's ack")
            assert "future_stamp" in next(a for a in acks
                                          if a.command_id == future.command_id).detail
            assert all(a.phase is not FlightPhase.RTL for a in agents.values())

            code, out = await ctl(configs[OPERATOR_CN], "abort")
            assert code == 0 and "applied: abort" in out, out
            assert all(a.phase is FlightPhase.RTL for a in agents.values())  # on_abort: rtl
            assert await asyncio.wait_for(leader.wait(), 20) == EXIT_ABORTED
            print(f"go: ctl start to applied {go_s:.2f} s")
        finally:
            if leader.returncode is None:
                leader.kill()
                await leader.wait()
            log.close()
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            for a in agents.values():
                a.session.close()
            operator.close()

    try:
        asyncio.run(asyncio.wait_for(body(), 150))
    finally:
        router.close()
    document = json.loads(summary.read_text())
    assert document["aborted"] is True
    assert document["rejected"].get("unknown_operator") == 1
    assert document["rejected"].get("command_replay") == 1
    assert document["rejected"].get("future_stamp") == 1
    events = [json.loads(line) for line in journal.read_text().splitlines()]
    commands = [(e["action"], e["result"]) for e in events if e["event"] == "command"]
    assert ("go", "accepted") in commands and ("go", "applied") in commands
    assert ("abort", "applied") in commands
    orders = [e for e in events if e["event"] == "order"]
    assert orders[-1]["orders"]["u1"][0] == "rtl"


def test_ctl_refuses_bad_usage_and_an_unauthenticated_config_in_one_line(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from agent.cli.main import main

    plain = tmp_path / "plain.json5"
    plain.write_text(json.dumps({"mode": "client", "connect": {"endpoints": ["tcp/127.0.0.1:1"]}}))
    for argv, needle in ((["ctl", "release", "--zenoh", str(plain)], "release needs the UAV"),
                         (["ctl", "go", "--zenoh", str(plain)], "--insecure"),
                         (["ctl", "go", "bad/id", "--zenoh", str(plain)], "UAV"),
                         (["ctl", "go", "--zenoh", str(plain), "--wait", "0"], "--wait")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], (argv, err)
