"""The recorder loses nothing: a new file per start, rotation, a full disk for real.

The full disk is a tiny tmpfs mounted for the test (this needs root, or CAP_SYS_ADMIN);
where mounting is impossible those tests are skipped and say why.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from planner.scenario import load_scenario
from planner.tasking import assign_mission
from replay.reader import Recording, is_complete, read_messages
from replay.recorder import (
    PART_METADATA_NAME,
    IfExists,
    Recorder,
    part_path,
)
from replay.replayer import recorded_solves, replay_file
from replay.solve_log import TOPIC_COSTMAP, TOPIC_OBSTACLES, TOPIC_SOLVE, SolveRecorder

REPO = Path(__file__).resolve().parents[1]
SCHEMA = {"type": "object"}


class FakeClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _payload(i: int) -> dict[str, object]:
    return {"i": i, "pad": "x" * 200}


def _indices(paths: list[Path] | tuple[Path, ...]) -> list[int]:
    return [int(m.payload["i"]) for p in paths for m in read_messages(p)]


# ---- a new file per start ----------------------------------------------------------------


def test_a_restart_never_overwrites(tmp_path: Path) -> None:
    path = tmp_path / "uav1.mcap"
    first = Recorder(path, if_exists=IfExists.NEW_NAME)
    first.register("/t", "T", SCHEMA)
    first.write("/t", 1, _payload(1))
    first.close()
    second = Recorder(path, if_exists=IfExists.NEW_NAME)
    third = Recorder(path, if_exists=IfExists.NEW_NAME)
    assert (first.path, second.path, third.path) == (
        path, tmp_path / "uav1-1.mcap", tmp_path / "uav1-2.mcap")
    second.close()
    third.close()
    assert _indices([path]) == [1]  # the first recording is untouched
    with pytest.raises(FileExistsError):
        Recorder(path)


def test_solve_recorder_defaults_to_a_new_name(tmp_path: Path) -> None:
    path = tmp_path / "a.mcap"
    path.write_bytes(b"the crash recording")
    rec = SolveRecorder.open(path, None, source="test")
    rec.close()
    assert rec.path == tmp_path / "a-1.mcap" and path.read_bytes() == b"the crash recording"


# ---- rotation ----------------------------------------------------------------------------


def test_rotation_makes_complete_parts_that_keep_every_message(tmp_path: Path) -> None:
    clock = FakeClock()
    rec = Recorder(tmp_path / "r.mcap", max_file_bytes=20_000, chunk_size=2_000,
                   compression="none", clock=clock, metadata={"m": {"k": "v"}})
    rec.register("/t", "T", SCHEMA)
    rec.add_attachment("scenario", b"name: x\n", log_time_ns=0)
    for i in range(400):
        rec.write("/t", i + 1, _payload(i))
    rec.close()
    paths = rec.paths
    assert len(paths) >= 4 and paths[1] == part_path(tmp_path / "r.mcap", 2)
    assert paths[1].name == "r.part002.mcap"
    assert _indices(paths) == list(range(400))
    for n, p in enumerate(paths, start=1):
        assert is_complete(p)
        assert p.stat().st_size < 20_000 + 6_000  # the cap plus one chunk and the summary
        r = Recording(p)
        assert r.metadata()["m"] == {"k": "v"}
        assert [a.name for a in r.attachments()] == ["scenario"]
        if n > 1:
            assert r.metadata()[PART_METADATA_NAME] == {
                "part": str(n), "first_file": "r.mcap", "previous_file": paths[n - 2].name}
    seq = [m.sequence for p in paths for m in read_messages(p)]
    assert seq == list(range(400))  # sequence numbers go on across parts


def test_a_rotated_part_replays_alone(tmp_path: Path) -> None:
    scenario = load_scenario(REPO / "examples" / "paper-2d.yaml")
    ma = assign_mission(scenario)
    from planner.mission import fly_mission

    rec = SolveRecorder.open(tmp_path / "plan.mcap", scenario, source="skein plan",
                             max_file_bytes=40_000)
    fly_mission(scenario, ma.routes(), on_solve=rec.solve, max_steps=6)
    rec.close()
    parts = rec.paths
    assert len(parts) >= 2
    total = 0
    for p in parts[1:]:  # later parts: their solves name obstacle sets and cost maps
        topics = {m.topic for m in read_messages(p)}
        assert {TOPIC_SOLVE, TOPIC_OBSTACLES, TOPIC_COSTMAP} <= topics
        summary = replay_file(p)
        assert summary.verdicts and all(v.ok for v in summary.verdicts), p
        total += len(summary.verdicts)
    assert total == sum(len(list(recorded_solves(p))) for p in parts[1:])
    assert sum(len(list(recorded_solves(p))) for p in parts) == 4 * 6  # every solve, once


# ---- write errors on a real full disk ------------------------------------------------------


@contextlib.contextmanager
def tiny_tmpfs(tmp_path: Path, size_kib: int) -> Iterator[Path]:
    mount = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size_kib}k", "tmpfs",
                           str(mount)], capture_output=True, text=True)
    if proc.returncode != 0:
        # A real full disk needs a filesystem the test may fill: mounting a tmpfs needs
        # root or CAP_SYS_ADMIN (CI runs as root, so CI runs these). Without it the
        # recorder's ENOSPC path is still exercised by test_dev_full_write_errors_never_raise.
        pytest.skip(f"a real full disk is a small tmpfs mounted here, which needs root or "
                    f"CAP_SYS_ADMIN ({proc.stderr.strip()}); the recorder's ENOSPC path is "
                    f"still run by test_dev_full_write_errors_never_raise")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def _fill(directory: Path) -> Path:
    """Fill the file system to the last byte; the filler file is returned."""
    filler = directory / "filler"
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        for size in (65536, 4096, 1):
            with contextlib.suppress(OSError):
                while True:
                    os.write(fd, b"\0" * size)
    finally:
        os.close(fd)
    return filler


@pytest.mark.integration
def test_enospc_is_counted_retried_and_loses_nothing(tmp_path: Path) -> None:
    with tiny_tmpfs(tmp_path, 512) as disk:
        clock = FakeClock()
        rec = Recorder(disk / "r.mcap", compression="none", chunk_size=1_000, clock=clock,
                       flush_interval_s=0.25, retry_interval_s=0.5)
        rec.register("/t", "T", SCHEMA)
        for i in range(50):
            rec.write("/t", i + 1, _payload(i))
        assert rec.health.write_errors == 0
        filler = _fill(disk)
        for i in range(50, 300):  # the disk is full: nothing raises
            clock.t += 0.05
            rec.write("/t", i + 1, _payload(i))
        health = rec.health
        assert health.write_errors > 0 and health.last_error == "ENOSPC"
        assert health.degraded and health.unwritten_bytes > 0 and health.dropped_messages == 0
        errors = health.write_errors
        assert errors < 250 / 10 + 2  # retried at most every retry_interval_s, not per write
        filler.unlink()  # space again: the waiting bytes go out in order
        clock.t += 1.0
        rec.poll()
        assert rec.health.unwritten_bytes == 0 and not rec.health.degraded
        for i in range(300, 320):
            rec.write("/t", i + 1, _payload(i))
        rec.close()
        assert is_complete(disk / "r.mcap")
        assert _indices([disk / "r.mcap"]) == list(range(320))


@pytest.mark.integration
def test_a_disk_that_stays_full_drops_at_the_cap_and_close_does_not_raise(
    tmp_path: Path, caplog: pytest.LogCaptureFixture,
) -> None:
    with tiny_tmpfs(tmp_path, 256) as disk:
        clock = FakeClock()
        rec = Recorder(disk / "r.mcap", compression="none", chunk_size=1_000, clock=clock,
                       max_unwritten_bytes=20_000, background_flush=False)
        rec.register("/t", "T", SCHEMA)
        _fill(disk)
        for i in range(400):
            clock.t += 0.05
            rec.write("/t", i + 1, _payload(i))
        health = rec.health
        assert health.dropped_messages > 0 and health.write_errors > 0
        assert health.unwritten_bytes < 20_000 + 2_000  # the cap (plus one chunk)
        with caplog.at_level(logging.ERROR, logger="replay.recorder"):
            rec.close()  # must not raise
        assert rec.closed
        assert "could not be written" in caplog.text and "ENOSPC" in caplog.text
        rec.close()  # idempotent


def test_dev_full_write_errors_never_raise(tmp_path: Path) -> None:
    """/dev/full fails every write with ENOSPC: a symlink makes it the recording."""
    if not os.path.exists("/dev/full"):
        # /dev/full is Linux's always-full device (every write fails with ENOSPC); elsewhere
        # the full-disk path is exercised by the tmpfs tests above.
        pytest.skip("needs Linux's /dev/full (every write fails with ENOSPC), absent on this "
                    "system; the full-disk path is still run by the tmpfs tests")
    link = tmp_path / "full.mcap"
    link.symlink_to("/dev/full")
    rec = Recorder(link, if_exists=IfExists.OVERWRITE, chunk_size=500, flush_interval_s=None,
                   max_unwritten_bytes=5_000, retry_interval_s=0.0)
    rec.register("/t", "T", SCHEMA)
    for i in range(100):
        rec.write("/t", i + 1, _payload(i))
    rec.flush()
    health = rec.health
    assert health.last_error == "ENOSPC" and health.dropped_messages > 0
    rec.close()


def test_recording_health_is_in_the_solve_recorder(tmp_path: Path) -> None:
    rec = SolveRecorder.open(tmp_path / "s.mcap", None, source="test")
    assert rec.health.write_errors == 0 and not rec.health.degraded and rec.health.parts == 1
    rec.close()


# ---- the agent's start-up check ----------------------------------------------------------


@pytest.mark.integration
def test_unwritable_recording_path_is_one_line_at_agent_start(tmp_path: Path) -> None:
    (tmp_path / "scenario.yaml").write_text((REPO / "examples" / "paper-2d.yaml").read_text())
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the recording folder should be")
    config = tmp_path / "agent.json"
    config.write_text(json.dumps({
        "uav_id": "uav1", "scenario": "scenario.yaml",
        "mavlink_url": "udpin://127.0.0.1:1", "zenoh": {"mode": "peer"}, "swarm": "s",
        "recording": str(blocker / "rec" / "{uav_id}.mcap"),
    }))
    proc = subprocess.run([sys.executable, "-m", "agent.cli", "agent", "--config", str(config),
                           "--insecure"],
                          capture_output=True, text=True, timeout=60, cwd=REPO)
    # --insecure (a plain zenoh config, no certificates here) says so on one warning line
    lines = [x for x in proc.stderr.strip().splitlines() if not x.startswith("warning: ")]
    assert proc.returncode == 2, proc.stderr
    assert len(lines) == 1 and lines[0].startswith("error: recording: cannot write in "), lines
    assert "Traceback" not in proc.stderr


def test_recording_max_file_mb_is_validated() -> None:
    from agent.agent_config import AgentConfigError, config_from_dict

    base = {"uav_id": "u", "scenario": "s.yaml", "mavlink_url": "udpin://h:1",
            "zenoh": {"mode": "peer"}, "swarm": "s"}
    assert config_from_dict(base).recording_max_file_bytes == 64 << 20
    assert config_from_dict({**base, "recording_max_file_mb": 2}).recording_max_file_bytes \
        == 2 << 20
    with pytest.raises(AgentConfigError, match=r"^recording_max_file_mb: must be in 1"):
        config_from_dict({**base, "recording_max_file_mb": 0.5})


# ---- a live agent on a full disk ---------------------------------------------------------


@pytest.mark.integration
@pytest.mark.slow
def test_a_live_agent_on_a_full_disk_flies_on_and_says_recording_is_degraded(
    tmp_path: Path,
) -> None:
    from comms.messages import AgentStatus, RecordingState
    from tests.agent_harness import eventually, flight, run

    with tiny_tmpfs(tmp_path, 2048) as disk:
        async def body() -> None:
            async with flight(tmp_path, time_scale=2.0,
                              recording=disk / "{uav_id}.mcap") as f:
                def last_status() -> AgentStatus | None:
                    s = [m for m in f.messages("status") if isinstance(m, AgentStatus)]
                    return s[-1] if s else None

                await eventually(lambda: (s := last_status()) is not None
                                 and s.recording is RecordingState.OK, 10.0, "recording ok")
                filler = _fill(disk)
                await f.send(f.assignment(1, ["wp1", "wp2"]))
                await eventually(lambda: (s := last_status()) is not None
                                 and s.recording is RecordingState.DEGRADED
                                 and s.recording_write_errors > 0, 30.0, "degraded")
                await eventually(lambda: "wp1" in f.agent.route.visited, 60.0, "flies on")
                filler.unlink()
                await eventually(lambda: (s := last_status()) is not None
                                 and s.recording is RecordingState.OK, 15.0, "recovered")
            path = f.agent.recording_path
            assert path is not None and is_complete(path)
            solves = list(recorded_solves(path))
            steps = [s.step for s in solves]
            assert steps == sorted(steps) and len(steps) == len(set(steps))
            assert max(steps) - min(steps) + 1 == len(steps)  # not one solve missing

        run(body, timeout_s=150.0)
