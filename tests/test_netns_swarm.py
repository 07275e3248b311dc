"""`skein swarm --hosts netns`: every UAV and the ground station a network namespace with
its own `skein router`, the routers a mesh on mTLS. The paper mission flies to completion
this way; the run's network (namespaces, veths, bridge) and every process are gone after
it, and after the launcher is interrupted (SIGINT) or killed (SIGKILL: the reaper).
Needs root (skipped otherwise, with the reason). ~30 s for the mission, ~15 s per
interruption (two UAVs) on 2 idle cores; two to three times that under load."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
import yaml
from cryptography import x509

from agent.cli.main import main
from agent.cli.swarm_hosts import leftovers, netns_problem
from tests.test_swarm import processes_mentioning, read_until_assigned

REPO = Path(__file__).resolve().parents[1]
PAPER = REPO / "examples" / "paper-2d.yaml"
UAVS = ("uav1", "uav2", "uav3", "uav4")
PROBLEM = netns_problem()
needs_netns = pytest.mark.skipif(
    PROBLEM is not None,
    reason=f"hosts as network namespaces cannot be made here: {PROBLEM}; they need root and "
           "iproute2, which CI has, so CI runs these. The swarm's processes on one host are "
           "run by tests/test_swarm.py; the network faults are run only here")
pytestmark = pytest.mark.integration


def command(scenario: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "agent.cli", "swarm", str(scenario), "--hosts", "netns",
            "--out", str(out), "--no-offline", "--no-plot", *extra]


def assert_torn_down(out: Path, timeout_s: float = 15.0) -> None:
    """No namespace, link or process of the run at `out` is left (waits up to timeout_s)."""
    tag = json.loads((out / "config" / "hosts.json").read_text())["tag"]
    deadline = time.monotonic() + timeout_s
    while (left := leftovers(tag) + [str(p) for p in processes_mentioning(str(out))]) \
            and time.monotonic() < deadline:
        time.sleep(0.2)
    assert left == []


def test_netns_refuses_without_root_in_one_line(monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert main(["swarm", str(PAPER), "--hosts", "netns"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "needs root" in err


def test_sim_only_runs_the_named_vehicles_and_refuses_an_unknown_one(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", str(PAPER), "--only", "uav9"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--only" in err and "uav9" in err


@needs_netns
@pytest.mark.slow
def test_paper_mission_flies_across_namespaces(tmp_path: Path) -> None:
    out = tmp_path / "paper"
    t0 = time.monotonic()
    proc = subprocess.run(command(PAPER, out, "--time-scale", "4", "--swarm", "paper"),
                          capture_output=True, text=True, timeout=240,
                          env={**os.environ, "PYTHONUNBUFFERED": "1"})
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["complete"] is True and summary["visited"] == 8
    assert summary["repeated_visits"] == {}
    assert sorted(summary["visits"]) == [f"wp{i}" for i in range(1, 9)]
    assert set(summary["vehicles"]) == set(UAVS)  # the four vehicles' figures, merged
    assert "each exactly once" in proc.stdout and "network namespaces" in proc.stdout
    layout = json.loads((out / "config" / "hosts.json").read_text())
    hosts = layout["hosts"]
    assert list(hosts) == ["ground", *UAVS]
    assert len({h["address"] for h in hosts.values()} | {layout["monitor"]}) == 5 + 1
    for i, uav in enumerate(UAVS):  # the mesh: the ground and every UAV before
        before = ["ground", *UAVS[:i]]
        assert hosts[uav]["connects"] == [hosts[h]["router"] for h in before]
        agent = yaml.safe_load((out / "config" / f"{uav}.yaml").read_text())
        client = json.loads(Path(agent["zenoh"]).read_text())
        assert client["connect"]["endpoints"] == ["tls/127.0.0.1:7447"]  # its own router
        cert = x509.load_pem_x509_certificate(
            (out / "config" / "tls" / f"router-{uav}.pem").read_bytes())
        sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        assert hosts[uav]["address"] in {str(a) for a in sans.get_values_for_type(
            x509.IPAddress)}
        assert " up (" in (out / "logs" / f"router-{uav}.log").read_text()
        stats = json.loads((out / "logs" / f"sim-{uav}-stats.json").read_text())
        assert list(stats["vehicles"]) == [uav]  # skein sim --only: its vehicle alone
    assert_torn_down(out, timeout_s=2.0)
    print(f"\nnetns paper mission: {wall:.1f} s wall, mission {summary['mission_time_s']:.1f} s")


def two_uavs(directory: Path) -> Path:
    """Two UAVs, four waypoints: a small swarm to interrupt (3 hosts)."""
    path = directory / "two.yaml"
    path.write_text(yaml.safe_dump({
        "name": "two", "dimensions": 2,
        "vehicles": [{"id": u, "start": [0, 30 * i], "v_max": 5.0, "a_max": 2.5}
                     for i, u in enumerate(("uav1", "uav2"))],
        "waypoints": [{"id": f"w{i}{k}", "position": [60 * k, 30 * i]}
                      for i in range(2) for k in (1, 2)],
    }))
    return path


@contextmanager
def started_until_assigned(out: Path) -> Iterator[subprocess.Popen[str]]:
    out.mkdir(parents=True)
    proc = subprocess.Popen(command(two_uavs(out.parent), out, "--time-scale", "2",
                                    "--swarm", "stop", "--no-record"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        read_until_assigned(proc, 90)
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()


@needs_netns
@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["sigint", "sigkill"])
def test_an_interrupted_launcher_leaves_no_namespace_link_or_process(
        tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "out"
    with started_until_assigned(out) as proc:
        assert processes_mentioning(str(out))
        tag = json.loads((out / "config" / "hosts.json").read_text())["tag"]
        assert len(leftovers(tag)) >= 3 + 3 + 1  # namespaces, veths, the bridge
        proc.send_signal(sig)
        proc.communicate(timeout=60)
        assert proc.returncode == (130 if sig == signal.SIGINT else -signal.SIGKILL)
    assert_torn_down(out)
