"""The MAVLink link as the vehicle sees it: setpoint gaps and simulator CPU.

N simulated vehicles are served from one thread; N MAVSDK adapters in this
process's event loop arm them, take off, switch to offboard and stream a
circling velocity at `--rate` Hz for `--seconds` (MAVSDK also re-sends the last
setpoint at 20 Hz by itself). Reported per fleet size: the gaps between
setpoints as each vehicle received them while in OFFBOARD (median, p99, max),
failsafes, and the CPU time of the simulator thread.

    .venv/bin/python bench/vehicle_link.py --counts 1,4,8 --seconds 15 --json out/vehicle_link.json
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import resource
import socket
import statistics
import threading
import time
from pathlib import Path

from agent.vehicle import MavsdkVehicle, SpeedLimits
from replay.sim.clock import RealTimeClock
from replay.sim.fleet import VehicleRunner, VehicleSpec, build_vehicle
from replay.sim.mavlink_vehicle import MavlinkVehicle


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _offboard_gaps(times: tuple[float, ...], start: float, end: float) -> list[float]:
    inside = [t for t in times if start <= t <= end]
    return [b - a for a, b in itertools.pairwise(inside)]


async def _fly(specs: list[VehicleSpec], seconds: float, rate_hz: float,
               clock: RealTimeClock) -> tuple[float, float]:
    limits = SpeedLimits(4.0)
    async with contextlib.AsyncExitStack() as stack:
        adapters = [await stack.enter_async_context(MavsdkVehicle(s.mavsdk_url, limits))
                    for s in specs]
        await asyncio.gather(*(a.arm() for a in adapters))
        await asyncio.gather(*(a.takeoff(altitude_m=3.0) for a in adapters))
        await asyncio.gather(*(a.start_offboard() for a in adapters))
        start = clock.link_s()
        period = 1.0 / rate_hz
        loop = asyncio.get_running_loop()
        t0 = loop.time()
        k = 0
        while loop.time() - t0 < seconds:
            phase = 0.5 * (loop.time() - t0)
            v = (2.0 * math.cos(phase), 2.0 * math.sin(phase), 0.0)
            await asyncio.gather(*(a.set_velocity_enu(v) for a in adapters))
            k += 1
            await asyncio.sleep(max(0.0, t0 + k * period - loop.time()))
        end = clock.link_s()
        await asyncio.gather(*(a.hold() for a in adapters))
    return start, end


def run(count: int, seconds: float, rate_hz: float) -> dict[str, float]:
    clock = RealTimeClock(1.0)
    specs = [VehicleSpec(f"uav{i}", _free_port(), (0.0, 4.0 * i, 0.0), 5.0, 3.0)
             for i in range(count)]
    vehicles: dict[str, MavlinkVehicle] = {s.uav_id: build_vehicle(s, clock) for s in specs}
    runner = VehicleRunner(vehicles, clock)
    stop = threading.Event()
    cpu: dict[str, float] = {}

    def serve() -> None:
        t = time.thread_time()
        runner.run(stop)
        cpu["sim"] = time.thread_time() - t

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    wall0 = time.monotonic()
    usage0 = resource.getrusage(resource.RUSAGE_SELF)
    try:
        start, end = asyncio.run(_fly(specs, seconds, rate_hz, clock))
    finally:
        stop.set()
        thread.join()
        runner.close()
    wall = time.monotonic() - wall0
    usage1 = resource.getrusage(resource.RUSAGE_SELF)
    gaps: list[float] = []
    failsafes = 0
    for v in vehicles.values():
        stats = v.stats
        gaps.extend(_offboard_gaps(stats.setpoint_times_s, start, end))
        failsafes += stats.failsafe_count
    gaps.sort()
    process_cpu = (usage1.ru_utime + usage1.ru_stime) - (usage0.ru_utime + usage0.ru_stime)
    return {
        "vehicles": count,
        "stream_s": end - start,
        "setpoints_per_vehicle_per_s": len(gaps) / max(end - start, 1e-9) / count,
        "gap_median_ms": 1000 * statistics.median(gaps),
        "gap_p99_ms": 1000 * gaps[int(0.99 * (len(gaps) - 1))],
        "gap_max_ms": 1000 * gaps[-1],
        "failsafes": failsafes,
        "sim_cpu_percent_per_vehicle": 100 * cpu["sim"] / wall / count,
        "process_cpu_percent": 100 * process_cpu / wall,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--counts", default="1,4,8", help="fleet sizes, comma separated")
    parser.add_argument("--seconds", type=float, default=15.0, help="streaming time per size")
    parser.add_argument("--rate", type=float, default=10.0, help="the adapter's setpoint rate, Hz")
    parser.add_argument("--json", type=Path, default=Path("out/vehicle_link.json"))
    args = parser.parse_args()
    rows = [run(int(n), args.seconds, args.rate) for n in args.counts.split(",")]
    cols = list(rows[0])
    print(" ".join(f"{c:>16}" for c in cols))
    for r in rows:
        print(" ".join(f"{r[c]:>16.1f}" if isinstance(r[c], float) else f"{r[c]:>16}"
                       for c in cols))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
