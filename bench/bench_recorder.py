"""Recorder throughput and file size for solve-sized messages.

Writes N solve-like messages (about 5 KB of JSON each: state, goals, obstacles,
the others' horizons, warm start, plan, binaries, timings) with each compression,
then reads them back through the index and linearly. Prints a table and writes
JSON.

    .venv/bin/python bench/bench_recorder.py [--messages 3000] [--json out/bench-recorder.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from replay.reader import read_messages
from replay.recorder import Recorder, encode_payload


def solve_message(i: int, rng: np.random.Generator) -> dict[str, Any]:
    """A stand-in for one recorded solve (inputs and outputs), about 5 KB as JSON."""
    n = 10
    return {
        "step": i,
        "uav": "uav1",
        "t_s": 0.5 * i,
        "state": {"position_enu_m": rng.normal(size=3), "velocity_enu_m_s": rng.normal(size=3)},
        "goals": [{"id": f"w{k}", "cost_map": "sha256:0123abcd"} for k in range(3)],
        "obstacles": [{"min": rng.normal(size=3), "max": rng.normal(size=3)} for _ in range(4)],
        "others": {"uav2": rng.normal(size=(n + 1, 3)), "uav3": rng.normal(size=(n + 1, 3))},
        "warm_start": rng.normal(size=(n + 1, 6)),
        "options": {"time_limit_s": 0.2, "mip_rel_gap": 1e-4, "seed": 0, "threads": 1},
        "status": "optimal",
        "objective": float(rng.normal()),
        "gap": 0.0,
        "plan": rng.normal(size=(n + 1, 6)),
        "binaries": rng.integers(0, 2, size=121),
        "setpoint_enu_m_s": rng.normal(size=3),
        "resort": "milp",
        "timings_s": {"build": 0.004, "solve": 0.043, "total": 0.05},
    }


def run(compression: str, messages: list[dict[str, Any]], folder: Path) -> dict[str, Any]:
    path = folder / f"bench-{compression}.mcap"
    t0 = time.perf_counter()
    with Recorder(path, compression=compression) as rec:
        rec.register("/uav1/solve", "skein.Solve", {"type": "object"})
        for i, payload in enumerate(messages):
            rec.write("/uav1/solve", i * 100_000_000, payload)
        payload_bytes = rec.payload_bytes
    write_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_indexed = sum(1 for _ in read_messages(path, use_index=True))
    read_index_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    n_linear = sum(1 for _ in read_messages(path, use_index=False))
    read_linear_s = time.perf_counter() - t0
    if n_indexed != len(messages) or n_linear != len(messages):
        raise RuntimeError("read back a different number of messages")
    size = path.stat().st_size
    n = len(messages)
    return {
        "compression": compression,
        "messages": n,
        "mean_payload_bytes": payload_bytes / n,
        "write_msgs_per_s": n / write_s,
        "read_index_msgs_per_s": n / read_index_s,
        "read_linear_msgs_per_s": n / read_linear_s,
        "file_bytes": size,
        "file_bytes_per_1000_msgs": size * 1000 / n,
        "compression_ratio": payload_bytes / size,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=3000)
    parser.add_argument("--json", type=Path, default=Path("out/bench-recorder.json"))
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    messages = [solve_message(i, rng) for i in range(args.messages)]
    t0 = time.perf_counter()
    for m in messages:
        encode_payload(m)
    encode_us = (time.perf_counter() - t0) / len(messages) * 1e6
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for compression in ("zstd", "lz4", "none"):
            rows.append(run(compression, messages, Path(tmp)))
    print(f"encode only: {encode_us:.0f} us per message")
    header = (
        f"{'compression':<12}{'payload B':>10}{'write msg/s':>13}{'read idx msg/s':>16}"
        f"{'read lin msg/s':>16}{'KB / 1000 msg':>15}{'ratio':>7}"
    )
    print(header)
    for r in rows:
        print(
            f"{r['compression']:<12}{r['mean_payload_bytes']:>10.0f}{r['write_msgs_per_s']:>13.0f}"
            f"{r['read_index_msgs_per_s']:>16.0f}{r['read_linear_msgs_per_s']:>16.0f}"
            f"{r['file_bytes_per_1000_msgs'] / 1000:>15.0f}{r['compression_ratio']:>7.2f}"
        )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"encode_us_per_msg": encode_us, "runs": rows}, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
