"""The simulated vehicle's two time bases.

- *sim time* drives the physics (and `time_boot_ms` in messages);
- *link time* is what the MAVLink peer lives in: heartbeat and telemetry rates,
  the offboard-loss timeout `COM_OF_LOSS_T`, and the setpoint arrival stamps.

`RealTimeClock` runs sim time at `time_scale` × wall time and link time at wall
time, so a sped-up demo still sees MAVSDK's 20 Hz setpoint resend as 20 Hz and
its heartbeat timeouts hold. `LockStepClock` has a single time that only moves
when the caller advances it: deterministic tests.
"""

from __future__ import annotations

import math
import time
from typing import Protocol


class ClockError(ValueError):
    """A clock was given a non-finite or negative time step or scale."""


class Clock(Protocol):
    """Both time bases, in seconds since the clock started."""

    def sim_s(self) -> float:
        """Physics time."""
        ...

    def link_s(self) -> float:
        """Time as the MAVLink peer experiences it."""
        ...


class LockStepClock:
    """One time base, moved only by `advance`: sim time and link time are the same."""

    def __init__(self, start_s: float = 0.0) -> None:
        if not math.isfinite(start_s) or start_s < 0.0:
            raise ClockError(f"start_s must be finite and >= 0, got {start_s!r}")
        self._t = float(start_s)

    def sim_s(self) -> float:
        return self._t

    def link_s(self) -> float:
        return self._t

    def advance(self, dt_s: float) -> float:
        """Move time forward by `dt_s` and return the new time."""
        if not math.isfinite(dt_s) or dt_s < 0.0:
            raise ClockError(f"dt_s must be finite and >= 0, got {dt_s!r}")
        self._t += float(dt_s)
        return self._t


class RealTimeClock:
    """Wall time (monotonic) for the link; wall time × `time_scale` for the physics."""

    def __init__(self, time_scale: float = 1.0) -> None:
        if not math.isfinite(time_scale) or time_scale <= 0.0:
            raise ClockError(f"time_scale must be finite and > 0, got {time_scale!r}")
        self.time_scale = float(time_scale)
        self._start = time.monotonic()

    def sim_s(self) -> float:
        return (time.monotonic() - self._start) * self.time_scale

    def link_s(self) -> float:
        return time.monotonic() - self._start
