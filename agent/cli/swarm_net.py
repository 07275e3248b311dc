"""The swarm across hosts, each host a network namespace on this machine
(`skein swarm SCENARIO --hosts netns`, root only).

    async with NetnsSwarm(SwarmOptions(scenario=..., out_dir=...)) as swarm:
        swarm.net.cut("uav1", "ground")      # agent.cli.swarm_hosts
        code = await swarm.wait_leader(timeout_s=120)

What it builds (agent.cli.swarm_hosts, agent.cli.swarm_net_config):

- a bridge in the root namespace and one namespace per host, each with a veth pair onto
  the bridge; addresses from a private /24 (ground .1, the UAVs .2, .3, ...; this
  process, the bridge, .254);
- the ground host: its router and the leader; each UAV host: its router, its simulated
  vehicle (`skein sim --only UAV`, MAVLink on the host's loopback) and its agent. Every
  router is a `skein router` process; the agents and the leader are clients of their
  own host's router, and the routers form a mesh (each to the ground and to every UAV
  before it), mTLS everywhere, the mesh's access control in every router;
- this process, in the root namespace, is a read-only client of the ground router on the
  operator's certificate (the display and the summary).

Configs and certificates go to OUT/config (zenoh-router-<host>.json5, zenoh-<name>.json5,
tls/), logs to OUT/logs, each vehicle's figures to OUT/logs/sim-<uav>-stats.json (merged
into sim-stats.json for the summary).

Tear-down: children by SIGINT, SIGTERM, SIGKILL as in the local swarm, then the routers,
then anything left in the namespaces is killed and the namespaces, veths and bridge are
deleted. A reaper process (its own process group) holds the list of process groups,
namespaces and links; if this process dies without tearing down (even by SIGKILL), the
reaper sees its pipe close and does it.
"""

from __future__ import annotations

import asyncio
import json
import signal
import time
from collections.abc import Callable
from typing import Any

from agent.cli.swarm import REAPER, Child, LocalSwarm, SwarmError, SwarmOptions
from agent.cli.swarm_hosts import NETNS_PREFIX, HostNetwork, NetnsError
from agent.cli.swarm_net_config import (
    GROUND,
    MeshPlan,
    client_settings,
    endpoint,
    mesh_access_control,
    router_cn,
    router_settings,
    write_json5,
    write_mesh_certs,
)
from comms.certs import OPERATOR_CN, SwarmCerts
from comms.session import SwarmSession
from replay.sim.fleet import DEFAULT_BASE_PORT

ROUTER_UP_TIMEOUT_S = 30.0



class NetnsSwarm(LocalSwarm):
    """The swarm of `options` with every host in a network namespace of its own."""

    def __init__(self, options: SwarmOptions, *, log: Callable[[str], None] = print) -> None:
        if not options.secure:
            raise SwarmError("the namespace swarm runs on mTLS only (no --insecure)")
        super().__init__(options, log=log)
        self.hosts = (GROUND, *self.uav_ids)
        self.net = HostNetwork(self.hosts)
        self.plan = MeshPlan(self.hosts, self.net.addresses())
        self.routers: dict[str, Child] = {}
        self.sims: dict[str, Child] = {}
        self.timings: dict[str, float] = {}
        """Set-up durations [s]: network, the ground router up, every router up, start
        (all, until every process runs and every router is up)."""
        self._router_starts: dict[str, int] = {}
        self._certs: SwarmCerts | None = None
        self._torn_down = False

    # --- start ----------------------------------------------------------------------

    async def start(self) -> None:
        t0 = time.monotonic()
        loop = asyncio.get_running_loop()
        for sub in ("config", "logs"):
            (self.out / sub).mkdir(parents=True, exist_ok=True)
        self._reaper = await asyncio.create_subprocess_exec(
            self.options.python, "-c", REAPER, stdin=asyncio.subprocess.PIPE,
            stdout=asyncio.subprocess.DEVNULL, stderr=asyncio.subprocess.DEVNULL,
            process_group=0)
        try:
            self.net.create(self._announce)  # ~0.1 s of ip commands; nothing else runs yet
        except NetnsError as exc:
            raise SwarmError(f"could not build the host network: {exc}") from None
        self.timings["network_s"] = time.monotonic() - t0
        self._write_configs()
        (self.out / "config" / "hosts.json").write_text(json.dumps(self.layout(), indent=1)
                                                        + "\n")
        self.log(f"hosts: {len(self.hosts)} network namespaces {NETNS_PREFIX}{self.net.tag}-*"
                 f" on bridge {self.net.bridge} ({self.net.prefix}.0/24; this host "
                 f"{self.net.bridge_address})")
        t1 = time.monotonic()
        for host in self.hosts:  # the ground first: the others connect to it
            await self.start_router(host, wait=False)
        # only the ground's is waited for (this process connects to it); the others come
        # up while the vehicles and agents start (a client waits for its router)
        await self.wait_router(GROUND)
        self.timings["ground_router_s"] = time.monotonic() - t1
        assert self._certs is not None
        self.hub = SwarmSession.open(
            client_settings(self._certs, OPERATOR_CN, endpoint(self.net[GROUND].address)),
            self.options.swarm)
        self._watch(self.hub, loop)
        self.started_at = time.monotonic()
        self.base_port = DEFAULT_BASE_PORT
        stats = self.out / "logs"
        for uav_id in self.uav_ids:
            self.sims[uav_id] = await self._spawn(f"sim-{uav_id}", [
                "sim", str(self.scenario_path), "--only", uav_id,
                "--base-port", str(self.base_port),
                "--time-scale", f"{self.options.time_scale:g}",
                "--stats", str(stats / f"sim-{uav_id}-stats.json"), *self.options.sim_args])
        self.sim = self.sims[self.uav_ids[0]]
        for i, uav_id in enumerate(self.uav_ids):
            self._write_agent_config(uav_id, self.base_port + i)
            await self.start_agent(uav_id)
        await self.start_leader()
        await asyncio.gather(*(self.wait_router(h) for h in self.hosts))
        self.timings["routers_s"] = time.monotonic() - t1
        self.timings["start_s"] = time.monotonic() - t0
        # the scripted operator (go once the fleet is ready, ...): `skein ctl` on the
        # ground, on the operator's certificate
        self._operator_task = asyncio.create_task(self._operate())

    def layout(self) -> dict[str, Any]:
        """The network of the run (OUT/config/hosts.json): tag, bridge, hosts."""
        return {"tag": self.net.tag, "bridge": self.net.bridge,
                "subnet": f"{self.net.prefix}.0/24", "monitor": self.net.bridge_address,
                "hosts": {name: {"netns": h.netns, "address": h.address, "veth": h.outer,
                                 "router": self.plan.endpoint(name),
                                 "connects": self.plan.connects(name)}
                          for name, h in self.net.hosts.items()}}

    def _announce(self, kind: str, name: str) -> None:
        """Tell the reaper about a namespace or link before it is made."""
        reaper = self._reaper
        if reaper is not None and reaper.stdin is not None:
            reaper.stdin.write(f"{kind} {name}\n".encode())

    def _write_configs(self) -> None:
        config = self.out / "config"
        certs = write_mesh_certs(self._tls_dir, self.options.swarm, self.uav_ids,
                                 self.plan.addresses)
        self._certs = certs
        acl = mesh_access_control(self.options.swarm, self.uav_ids,
                                  [router_cn(h) for h in self.hosts])
        for host in self.hosts:
            write_json5(config / f"zenoh-router-{host}.json5",
                        router_settings(certs, self.plan, host, acl))
        local = endpoint("127.0.0.1", self.plan.port(GROUND))
        for name in (*self.uav_ids, "leader"):
            write_json5(self._zenoh_path(name), client_settings(certs, name, local))
        write_json5(self._zenoh_path(OPERATOR_CN),
                    client_settings(certs, OPERATOR_CN, endpoint(self.net[GROUND].address)))

    def host_of(self, child: str) -> str:
        """The host a child runs on, by its name."""
        for prefix in ("router-", "sim-"):
            if child.startswith(prefix) and child[len(prefix):] in self.net.hosts:
                return child[len(prefix):]
        if child in self.uav_ids:
            return child
        base, _, n = child.rpartition("-")
        if n.isdigit() and base in self.uav_ids:  # an agent started again ("uav1-2")
            return base
        return GROUND  # the leader(s), the operator's `skein ctl`

    def _exec_prefix(self, name: str) -> list[str]:
        return self.net[self.host_of(name)].exec_prefix()

    async def start_router(self, host: str, *, wait: bool = True) -> Child:
        """Start `host`'s router (again, after `kill_router`)."""
        old = self.routers.get(host)
        if old is not None and old.running:
            raise SwarmError(f"the router of {host} is already running")
        if old is not None:
            await old.stop()
        config = self.out / "config" / f"zenoh-router-{host}.json5"
        child = await self._spawn(f"router-{host}", ["router", "--config", str(config)])
        self._router_starts[host] = len(child.log_text().splitlines())
        self.routers[host] = child
        if wait:
            await self.wait_router(host)
        return child

    async def wait_router(self, host: str, timeout_s: float = ROUTER_UP_TIMEOUT_S) -> None:
        """Wait until `host`'s router says it is up (in its log, after its latest start)."""
        child = self.routers[host]
        skip = self._router_starts.get(host, 0)
        deadline = time.monotonic() + timeout_s
        while not any(" up (" in line
                      for line in child.log_text().splitlines()[skip:]):
            if not child.running:
                raise SwarmError(f"the router of {host} exited (code {child.returncode}); "
                                 f"see {child.log_path}")
            if time.monotonic() >= deadline:
                raise SwarmError(f"the router of {host} was not up after {timeout_s:g} s")
            await asyncio.sleep(0.05)

    def kill_router(self, host: str, sig: int = signal.SIGKILL) -> None:
        self.routers[host].send_signal(sig)

    # --- running --------------------------------------------------------------------

    def check_children(self) -> None:
        self._forget_exited()
        for uav_id, sim in self.sims.items():
            if not sim.running:
                raise SwarmError(f"the simulated vehicle of {uav_id} exited (code "
                                 f"{sim.returncode}); see {sim.log_path}")

    def _children(self) -> list[Child]:
        return [*super()._children(), *self.sims.values(), *self.routers.values()]

    # --- the end --------------------------------------------------------------------

    async def stop_children(self, settle_s: float = 0.0) -> None:
        """Stop the leaders, the agents, the vehicles (as the local swarm), then merge the
        vehicles' figures into one file for the summary. The routers stay (close)."""
        await super().stop_children(settle_s)
        await asyncio.gather(*(c.stop() for c in self.sims.values()))
        for child in self._children():
            child.close_log()
        self._merge_sim_stats()

    def _merge_sim_stats(self) -> None:
        merged: dict[str, Any] = {}
        vehicles: dict[str, Any] = {}
        for uav_id in self.sims:
            path = self.out / "logs" / f"sim-{uav_id}-stats.json"
            try:
                doc = json.loads(path.read_text())
            except (OSError, ValueError):
                continue
            if isinstance(doc, dict) and isinstance(doc.get("vehicles"), dict):
                merged = {k: v for k, v in doc.items() if k != "vehicles"}
                vehicles.update(doc["vehicles"])
        if merged:
            self._sim_stats.write_text(json.dumps({**merged, "vehicles": vehicles},
                                                  indent=1) + "\n")

    async def _tear_down(self) -> None:
        """Stop the routers, delete the namespaces and links (once)."""
        await asyncio.gather(*(c.stop(signal.SIGTERM) for c in self.routers.values()),
                             return_exceptions=True)
        if not self._torn_down:
            self._torn_down = True
            errors = await asyncio.to_thread(self.net.delete)
            for error in errors:
                self.log(f"tear-down: {error}")


__all__ = ["NetnsSwarm"]
