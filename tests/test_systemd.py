"""The unit files in systemd/ pass `systemd-analyze verify` (with ExecStart pointing at this
checkout), and say what the agent relies on."""

from __future__ import annotations

import configparser
import os
import shutil
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNITS = REPO / "systemd"
PREFIX = "/opt/skein"
ANALYZE = shutil.which("systemd-analyze")
ZENOHD = "/usr/bin/zenohd"

needs_systemd_analyze = pytest.mark.skipif(
    ANALYZE is None,
    reason="systemd-analyze is not on PATH: it is part of systemd (not installable from "
           "PyPI), absent in containers without systemd; the units' contents are still "
           "checked by the parsing tests in this file, and `verify` runs wherever systemd "
           "is installed")


def _unit(name: str) -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None,
                                       comment_prefixes=("#", ";"))
    parser.optionxform = str  # keys are case-sensitive
    parser.read_string((UNITS / name).read_text())
    return parser


def _stage(tmp_path: Path) -> Path:
    """Copies of the units with /opt/skein replaced by the repository root. zenohd is not
    part of this project: where it is not installed, its unit's ExecStart is pointed at a
    stand-in script so that everything else in that unit is still verified."""
    staged = tmp_path / "units"
    staged.mkdir()
    for unit in sorted(UNITS.glob("*.service")):
        text = unit.read_text().replace(PREFIX, str(REPO))
        if unit.name == "zenohd.service" and not os.access(ZENOHD, os.X_OK):
            stand_in = tmp_path / "zenohd"
            stand_in.write_text("#!/bin/sh\nexit 0\n")
            stand_in.chmod(0o755)
            text = text.replace(ZENOHD, str(stand_in))
        (staged / unit.name).write_text(text)
    (staged / "skein-agent@uav1.service").symlink_to(staged / "skein-agent@.service")
    return staged


@needs_systemd_analyze
def test_units_pass_systemd_analyze_verify(tmp_path) -> None:
    staged = _stage(tmp_path)
    assert (REPO / ".venv" / "bin" / "skein").exists(), "ExecStart must exist for verify"
    units = [staged / "skein-agent@uav1.service", staged / "skein-leader.service",
             staged / "skein-router.service", staged / "zenohd.service"]
    result = subprocess.run([ANALYZE, "verify", "--man=no", *map(str, units)],
                            capture_output=True, text=True, timeout=60, check=False)
    ours = [line for line in (result.stdout + result.stderr).splitlines()
            if any(u.name.split("@")[0] in line for u in units)]
    assert result.returncode == 0, result.stderr
    assert ours == [], "\n".join(ours)  # warnings too: an unknown key is only a warning


@needs_systemd_analyze
def test_verify_would_catch_a_mistake(tmp_path) -> None:
    assert ANALYZE is not None
    bad = tmp_path / "skein-agent@.service"
    bad.write_text((UNITS / "skein-agent@.service").read_text()
                   .replace(PREFIX, str(REPO)).replace("WatchdogSec=", "WatchdogSecs="))
    (tmp_path / "skein-agent@uav1.service").symlink_to(bad)
    result = subprocess.run([ANALYZE, "verify", "--man=no",
                             str(tmp_path / "skein-agent@uav1.service")],
                            capture_output=True, text=True, timeout=60, check=False)
    assert "WatchdogSecs" in result.stderr


def test_agent_unit_is_a_notify_service_with_a_watchdog_per_uav() -> None:
    service = _unit("skein-agent@.service")["Service"]
    assert service["Type"] == "notify"
    assert service["NotifyAccess"] == "main"
    assert service["Restart"] == "on-failure"
    assert int(service["WatchdogSec"]) > 0
    exec_start = service["ExecStart"].split()
    assert exec_start[0] == f"{PREFIX}/.venv/bin/skein"
    assert exec_start[1:3] == ["agent", "--config"]
    assert exec_start[exec_start.index("--uav-id") + 1] == "%i"
    assert "EnvironmentFile" in service
    # the agent's own flags exist
    from agent.cli.main import build_parser

    args = build_parser().parse_args(["agent", "--config", "x.yaml", "--uav-id", "uav1",
                                      "--log-level", "info"])
    assert args.uav_id == "uav1"


def test_leader_unit_runs_the_leader_command() -> None:
    service = _unit("skein-leader.service")["Service"]
    exec_start = service["ExecStart"].split()
    assert exec_start[:2] == [f"{PREFIX}/.venv/bin/skein", "leader"]
    assert service["Restart"] == "on-failure"
    from agent.cli.main import build_parser

    args = build_parser().parse_args(["leader", "s.yaml", "--zenoh", "z.json5", "--swarm", "s"])
    assert args.swarm == "s"


def test_units_and_examples_use_the_mtls_configs_of_skein_certs() -> None:
    """The deployment is secure by default: the leader's, each agent's and the router's
    zenoh configs are the mTLS (+ access control) files that `skein certs` writes."""
    leader = (UNITS / "skein-leader.service").read_text()  # several Environment= lines
    assert "Environment=SKEIN_ZENOH_CONFIG=/etc/skein/tls/zenoh-leader.json5\n" in leader
    assert "/etc/skein/tls/zenoh-leader.json5" in (UNITS / "leader.env.example").read_text()
    zenohd = (UNITS / "zenohd.service").read_text()
    assert "Environment=ZENOHD_CONFIG=/etc/skein/tls/zenoh-router.json5\n" in zenohd
    assert _unit("zenohd.service")["Service"]["SupplementaryGroups"] == "skein"
    import yaml

    from agent.agent_config import config_from_dict

    example = yaml.safe_load((UNITS / "agent.yaml.example").read_text())
    config = config_from_dict(example, base_dir=Path("/etc/skein"), uav_id="uav3")
    assert config.zenoh == Path("/etc/skein/tls/zenoh-uav3.json5")
    assert config.leader_id == "leader"
    assert "skein certs" in (UNITS / "README.md").read_text()
