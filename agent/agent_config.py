"""The agent's configuration file (`skein agent --config FILE`), read strictly.

YAML or JSON with the same structure; unknown keys are errors, and every error
is one line naming the field (a :class:`planner.fields.ScenarioError`, exit
code 2 on the command line). Relative paths are relative to the config file.
The agent never arms by itself: it takes off on the operator's go (`skein ctl go`,
relayed by the leader as a FlightOrder), so the former ``takeoff`` key is an error.

    uav_id: uav1                          # this UAV (a scenario vehicle id)
    scenario: paper-2d.yaml               # map, vehicle limits, dt / horizon / budget
    mavlink_url: udpin://127.0.0.1:14540  # MAVSDK connection URL of the autopilot
    zenoh: zenoh-{uav_id}.json5           # zenoh config file ({uav_id} filled in), or a mapping
    swarm: demo                           # swarm name: keys live under skein/<swarm>/
    leader_id: leader                     # optional: assignments only from this leader id
    recording: out/uav1.mcap              # optional: record every solve (MCAP); never
                                          # overwritten: a restart writes uav1-1.mcap
    time_scale: 1.0                       # optional: the vehicle runs this much faster
    # optional tuning, defaults shown:
    takeoff_altitude_m: null              # null: 2D the scenario's cruise_altitude_m,
                                          # 3D the autopilot's MIS_TAKEOFF_ALT
    budget_s: null                        # budget per step [s, scenario time]; null: scenario
    setpoint_rate_hz: 20                  # velocity setpoints to the autopilot, >= 10
    state_rate_hz: 10                     # UavState publications, >= 5
    link_timeout_s: 1.0                   # no telemetry for this long [s, wall]: link lost
    connect_timeout_s: 30.0               # wait this long for the autopilot at start [s, wall]
    recording_max_file_mb: 64             # rotate the recording into a new part at this size
    start_tolerance_m: 5.0                # refuse to arm farther than this from the start [m]
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from planner.fields import (
    Fields,
    ScenarioError,
    as_float,
    as_str,
    describe,
    is_valid_id,
    positive,
    type_name,
)
from planner.scenario_text import read_document

MIN_SETPOINT_RATE_HZ = 10.0
MIN_STATE_RATE_HZ = 5.0
MAX_RATE_HZ = 200.0
MAX_TIME_SCALE = 100.0
REMOVED_TAKEOFF = "removed; the agent takes off on the operator's go (skein ctl go)"


class AgentConfigError(ScenarioError):
    """A field of the agent's configuration is missing, unknown or wrong."""


@dataclass(frozen=True)
class AgentConfig:
    """One agent's settings (units in the names; wall = real seconds, whatever the time scale).

    `zenoh` is a path to a zenoh config file or the settings mapping itself.
    `time_scale` > 1 when the (simulated) vehicle runs faster than real time: every step
    then takes `dt / time_scale` wall seconds and its solve `budget / time_scale`.
    """

    uav_id: str
    scenario: Path
    mavlink_url: str
    zenoh: Path | Mapping[str, Any]
    swarm: str
    leader_id: str = "leader"
    """Assignments are followed only from this leader id (agent.trust)."""
    recording: Path | None = None
    time_scale: float = 1.0
    takeoff_altitude_m: float | None = None
    budget_s: float | None = None
    setpoint_rate_hz: float = 20.0
    state_rate_hz: float = 10.0
    link_timeout_s: float = 1.0
    connect_timeout_s: float = 30.0
    recording_max_file_mb: float = 64.0
    """A recording file this large is finished and the next part begun [MiB]."""
    start_tolerance_m: float = 5.0
    """Before arming, the vehicle must stand this close to its scenario start (horizontally,
    in the scenario frame through the vehicle's global origin) [m]."""

    @property
    def recording_max_file_bytes(self) -> int:
        return int(self.recording_max_file_mb * (1 << 20))


class _Missing:
    pass


_MISSING: Any = _Missing()


def _path(base: Path) -> Callable[[object, str], Path]:
    def convert(value: object, where: str) -> Path:
        text = as_str(value, where)
        if not text.strip():
            raise AgentConfigError(where, "must not be empty")
        p = Path(text).expanduser()
        return p if p.is_absolute() else base / p
    return convert


def _identifier(value: object, where: str) -> str:
    text = as_str(value, where)
    if not is_valid_id(text):
        raise AgentConfigError(
            where, f"must be 1-64 letters, digits, '_', '.', '-' (first a letter or digit), "
                   f"got {describe(text)}")
    return text


def _url(value: object, where: str) -> str:
    text = as_str(value, where)
    scheme, sep, rest = text.partition("://")
    if not sep or not scheme or not rest:
        raise AgentConfigError(where, f"must be a MAVSDK URL like udpin://127.0.0.1:14540, "
                                      f"got {describe(text)}")
    return text


def _in_range(x: float, where: str, low: float, high: float) -> float:
    if not low <= x <= high:
        raise AgentConfigError(where, f"must be in {low:g} .. {high:g}, got {x:g}")
    return x


def config_from_dict(
    data: object,
    *,
    base_dir: Path = Path("."),
    uav_id: str | None = None,
    mavlink_url: str | None = None,
) -> AgentConfig:
    """Validate a parsed config mapping. `uav_id` / `mavlink_url` (command-line
    overrides) replace the file's values and make them optional there."""
    try:
        return _config(data, base_dir, uav_id, mavlink_url)
    except AgentConfigError:
        raise
    except ScenarioError as exc:  # from the shared field readers: same text, our type
        raise AgentConfigError(exc.path, exc.problem) from None


def _config(data: object, base_dir: Path, uav_id: str | None,
            mavlink_url: str | None) -> AgentConfig:
    if not isinstance(data, Mapping):
        raise AgentConfigError("config", f"must be a mapping, got {type_name(data)}")
    top = Fields(data, "")
    file_uav = top.get("uav_id", _identifier, _MISSING)
    if uav_id is not None:
        file_uav = _identifier(uav_id, "--uav-id")
    elif file_uav is _MISSING:
        raise AgentConfigError("uav_id", "missing required field (or give --uav-id)")
    scenario = top.get("scenario", _path(base_dir))
    url = top.get("mavlink_url", _url, _MISSING)
    if mavlink_url is not None:
        url = _url(mavlink_url, "--mavlink-url")
    elif url is _MISSING:
        raise AgentConfigError("mavlink_url", "missing required field (or give --mavlink-url)")
    zenoh = _zenoh(top, base_dir)
    if isinstance(zenoh, Path) and "{uav_id}" in str(zenoh):  # one file for a fleet
        zenoh = Path(str(zenoh).replace("{uav_id}", str(file_uav)))
    swarm = top.get("swarm", _identifier)
    leader_id = top.get("leader_id", _identifier, "leader")
    recording = top.get("recording", _optional(_path(base_dir)), None)
    time_scale = _in_range(positive(top.get("time_scale", as_float, 1.0), "time_scale"),
                           "time_scale", 1e-3, MAX_TIME_SCALE)
    if top.has("takeoff"):
        raise AgentConfigError("takeoff", REMOVED_TAKEOFF)
    takeoff_alt = top.get("takeoff_altitude_m", _optional(as_float), None)
    if takeoff_alt is not None:
        _in_range(takeoff_alt, "takeoff_altitude_m", 0.5, 500.0)
    budget_s = top.get("budget_s", _optional(as_float), None)
    if budget_s is not None:
        positive(budget_s, "budget_s")
    sp_rate = _in_range(top.get("setpoint_rate_hz", as_float, 20.0), "setpoint_rate_hz",
                        MIN_SETPOINT_RATE_HZ, MAX_RATE_HZ)
    st_rate = _in_range(top.get("state_rate_hz", as_float, 10.0), "state_rate_hz",
                        MIN_STATE_RATE_HZ, MAX_RATE_HZ)
    link_timeout = _in_range(top.get("link_timeout_s", as_float, 1.0), "link_timeout_s",
                             0.1, 30.0)
    connect_timeout = _in_range(top.get("connect_timeout_s", as_float, 30.0),
                                "connect_timeout_s", 0.5, 3600.0)
    max_file_mb = _in_range(top.get("recording_max_file_mb", as_float, 64.0),
                            "recording_max_file_mb", 1.0, 65536.0)
    start_tolerance = _in_range(top.get("start_tolerance_m", as_float, 5.0),
                                "start_tolerance_m", 0.1, 1000.0)
    top.done()
    return AgentConfig(
        uav_id=str(file_uav), scenario=scenario, mavlink_url=str(url), zenoh=zenoh, swarm=swarm,
        leader_id=leader_id, recording=recording, time_scale=time_scale,
        takeoff_altitude_m=takeoff_alt, budget_s=budget_s, setpoint_rate_hz=sp_rate,
        state_rate_hz=st_rate, link_timeout_s=link_timeout, connect_timeout_s=connect_timeout,
        recording_max_file_mb=max_file_mb, start_tolerance_m=start_tolerance,
    )


def _optional(convert: Any) -> Any:
    def wrapped(value: object, where: str) -> Any:
        return None if value is None else convert(value, where)
    return wrapped


def _zenoh(top: Fields, base_dir: Path) -> Path | Mapping[str, Any]:
    value = top.raw("zenoh")
    where = top.at("zenoh")
    if isinstance(value, Mapping):
        return dict(value)
    if isinstance(value, str):
        return _path(base_dir)(value, where)
    raise AgentConfigError(where, f"must be a zenoh config file path or a mapping, "
                                  f"got {type_name(value)}")


def load_agent_config(
    path: str | Path, *, uav_id: str | None = None, mavlink_url: str | None = None
) -> AgentConfig:
    """Read and validate an agent config file (YAML, or JSON by its `.json` suffix)."""
    p = Path(path)
    data = read_document(p, AgentConfigError)
    if data is None:
        raise AgentConfigError(str(p), "is empty")
    return config_from_dict(data, base_dir=p.resolve().parent, uav_id=uav_id,
                            mavlink_url=mavlink_url)


def check_recording_dir(directory: Path) -> None:
    """The recording's folder exists (or is made) and takes a new file; else an
    :class:`AgentConfigError` naming ``recording`` (one line at start-up, not a traceback
    once flying)."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".skein-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise AgentConfigError("recording", f"cannot write in {directory} ({reason})") from None


def wall_period_s(sim_period_s: float, time_scale: float) -> float:
    """A scenario-time period [s] in wall seconds at `time_scale`."""
    if not (math.isfinite(time_scale) and time_scale > 0.0):
        raise ValueError(f"time_scale must be finite and > 0, got {time_scale!r}")
    return sim_period_s / time_scale


__all__ = [
    "AgentConfig",
    "AgentConfigError",
    "check_recording_dir",
    "config_from_dict",
    "load_agent_config",
    "wall_period_s",
]
