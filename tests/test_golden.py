"""The golden recordings in tests/data/ replay bit for bit: the planner's behaviour is pinned.

A change that alters any solve fails here, naming the UAV and step. If the change
is meant, regenerate the recordings deliberately: `python -m replay.golden --write`.
"""

from __future__ import annotations

import pytest

from replay.golden import GOLDEN_SCENARIOS, golden_path
from replay.replayer import replay_file


@pytest.mark.slow
@pytest.mark.parametrize("name", GOLDEN_SCENARIOS)
def test_golden_recording_replays_identically(name: str) -> None:
    path = golden_path(name)
    assert path.is_file(), f"{path} is missing: regenerate with `python -m replay.golden --write`"
    summary = replay_file(path)
    assert summary.complete_file
    assert len(summary.verdicts) > 10
    problems = [f"{v.solve.name}: {v.kind}: {v.detail}" for v in summary.divergences]
    assert not problems, (
        f"{name}: the planner's behaviour changed at {problems[0]} ({len(problems)} solves "
        "differ); if that is intended, regenerate with `python -m replay.golden --write`")
    # Offline solves are not cut short by the clock: every one must be reproduced exactly.
    assert summary.counts() == {"identical": len(summary.verdicts)}
