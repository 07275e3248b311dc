"""Hosts as Linux network namespaces on one machine: one namespace per host, each with a
veth pair whose outer end is a port of one bridge in the root namespace; addresses from
one private /24 (the bridge itself has .254, so this machine's root namespace can reach
every host). Links are cut and healed by blackhole routes in the namespaces at both ends
(`ip route add blackhole ADDR/32`: a packet to the other side is dropped at once, both
ways), which cuts one pair of hosts without touching the others; a whole host is cut by
setting its veth down.

Everything is done with `ip` (iproute2) and needs root (CAP_NET_ADMIN and CAP_SYS_ADMIN).
Names carry a random tag per run, so runs never collide, and every namespace and link is
announced to a reaper before it is made (agent.cli.swarm_net), so nothing outlives an
interrupted run.
"""

from __future__ import annotations

import contextlib
import os
import random
import secrets
import shutil
import subprocess
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

NETNS_PREFIX = "skein-"
LINK_PREFIX = "sk"
BRIDGE_HOST = 254
"""The bridge's host number in the /24 (the root namespace's address)."""
FIRST_HOST = 1


class NetnsError(RuntimeError):
    """A namespace, link or route could not be made or removed."""


def netns_problem() -> str | None:
    """Why network namespaces cannot be made here (one phrase), or None."""
    if os.geteuid() != 0:
        return "needs root (network namespaces, veth pairs and a bridge need CAP_NET_ADMIN)"
    if shutil.which("ip") is None:
        return "needs the ip command (iproute2)"
    probe = f"{NETNS_PREFIX}probe-{secrets.token_hex(3)}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"cannot make a network namespace: {made.stderr.strip() or made.returncode}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run `ip ARGS`; NetnsError with its stderr if it fails and `check`."""
    done = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and done.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {done.stderr.strip()}")
    return done


@dataclass(frozen=True)
class Host:
    """One host: its namespace, its address, its veth pair (outer end on the bridge)."""

    name: str
    netns: str
    address: str
    outer: str
    inner: str

    def exec_prefix(self) -> list[str]:
        """Prefix of a command line that runs in this host's namespace."""
        return ["ip", "netns", "exec", self.netns]


class HostNetwork:
    """The namespaces, veth pairs and bridge of one run (`hosts` in order)."""

    def __init__(self, hosts: Sequence[str], *, tag: str | None = None,
                 subnet: str | None = None) -> None:
        if len(hosts) > BRIDGE_HOST - FIRST_HOST:
            raise NetnsError(f"at most {BRIDGE_HOST - FIRST_HOST} hosts, got {len(hosts)}")
        self.tag = tag if tag is not None else secrets.token_hex(2)
        self.prefix = subnet if subnet is not None else \
            f"10.{random.randint(200, 250)}.{random.randint(0, 255)}"
        self.bridge = f"{LINK_PREFIX}{self.tag}br"
        self.bridge_address = f"{self.prefix}.{BRIDGE_HOST}"
        self.hosts: dict[str, Host] = {}
        for i, name in enumerate(hosts):
            self.hosts[name] = Host(
                name, f"{NETNS_PREFIX}{self.tag}-{name}", f"{self.prefix}.{FIRST_HOST + i}",
                f"{LINK_PREFIX}{self.tag}h{i}", f"{LINK_PREFIX}{self.tag}n{i}")
        self.created_netns: list[str] = []
        self.created_links: list[str] = []
        self._cuts: set[tuple[str, str]] = set()

    def __getitem__(self, name: str) -> Host:
        return self.hosts[name]

    def addresses(self) -> dict[str, str]:
        return {name: h.address for name, h in self.hosts.items()}

    def create(self, announce: Callable[[str, str], None] = lambda kind, name: None) -> None:
        """Make the bridge, then each namespace and its veth pair. `announce(kind, name)`
        ("link" or "ns") is called before each is made (for the reaper)."""
        announce("link", self.bridge)
        ip("link", "add", self.bridge, "type", "bridge")
        self.created_links.append(self.bridge)
        ip("addr", "add", f"{self.bridge_address}/24", "dev", self.bridge)
        ip("link", "set", self.bridge, "up")
        for host in self.hosts.values():
            announce("ns", host.netns)
            ip("netns", "add", host.netns)
            self.created_netns.append(host.netns)
            announce("link", host.outer)
            ip("link", "add", host.outer, "type", "veth", "peer", "name", host.inner)
            self.created_links.append(host.outer)
            ip("link", "set", host.inner, "netns", host.netns)
            ip("link", "set", host.outer, "master", self.bridge)
            ip("link", "set", host.outer, "up")
            ip("-n", host.netns, "link", "set", "lo", "up")
            ip("-n", host.netns, "addr", "add", f"{host.address}/24", "dev", host.inner)
            ip("-n", host.netns, "link", "set", host.inner, "up")

    def pids(self) -> list[int]:
        """Every process still in one of the namespaces."""
        found: list[int] = []
        for netns in self.created_netns:
            done = ip("netns", "pids", netns, check=False)
            found += [int(p) for p in done.stdout.split() if p.isdigit()]
        return found

    def delete(self) -> list[str]:
        """Kill what is left in the namespaces, delete them and the links; the errors."""
        import signal

        errors: list[str] = []
        for pid in self.pids():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        for netns in reversed(self.created_netns):
            done = ip("netns", "del", netns, check=False)
            if done.returncode != 0:
                errors.append(f"netns {netns}: {done.stderr.strip()}")
        self.created_netns = []
        for link in reversed(self.created_links):
            done = ip("link", "del", link, check=False)
            if done.returncode != 0 and "Cannot find device" not in done.stderr:
                errors.append(f"link {link}: {done.stderr.strip()}")
        self.created_links = []
        return errors

    # --- faults ---------------------------------------------------------------------

    def cut(self, a: str, b: str) -> None:
        """Drop every packet between hosts `a` and `b` (both ways)."""
        for x, y in ((a, b), (b, a)):
            ip("-n", self.hosts[x].netns, "route", "add", "blackhole",
               f"{self.hosts[y].address}/32")
        self._cuts.add((a, b))

    def heal(self, a: str, b: str) -> None:
        """Undo `cut(a, b)`."""
        for x, y in ((a, b), (b, a)):
            ip("-n", self.hosts[x].netns, "route", "del", "blackhole",
               f"{self.hosts[y].address}/32", check=False)
        self._cuts.discard((a, b))

    def partition(self, groups: Iterable[Iterable[str]]) -> None:
        """Cut every pair of hosts in different groups (hosts in no group keep every link)."""
        sides = [list(g) for g in groups]
        for i, side in enumerate(sides):
            for other in sides[i + 1:]:
                for a in side:
                    for b in other:
                        self.cut(a, b)

    def heal_all(self) -> None:
        for a, b in sorted(self._cuts):
            self.heal(a, b)

    def set_link(self, host: str, up: bool) -> None:
        """A host's veth up or down (down: it is cut from every other host)."""
        ip("link", "set", self.hosts[host].outer, "up" if up else "down")


def leftovers(tag: str) -> list[str]:
    """Namespaces and links of run `tag` that still exist (a tear-down check)."""
    found = [n for n in ip("netns", "list").stdout.split()
             if n.startswith(f"{NETNS_PREFIX}{tag}-")]
    links = ip("-o", "link", "show").stdout.splitlines()
    found += [line.split(":")[1].strip().split("@")[0] for line in links
              if line.split(":")[1].strip().startswith(f"{LINK_PREFIX}{tag}")]
    return found


__all__ = ["Host", "HostNetwork", "NetnsError", "ip", "leftovers", "netns_problem"]
