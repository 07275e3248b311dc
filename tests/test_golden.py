"""The golden recordings in tests/data/ replay with no step diverged: the planner's behaviour
is pinned on any machine.

A step is `identical` (bit for bit) or `equivalent` (the recorded plan is still a solution
of the re-built model, as good within the proven gaps; README "Replay verdicts"); the
last digits may differ between CPUs and BLAS kernels, so both pass. A change that alters
what the planner would fly fails here, naming the UAV and step. If the change is meant,
regenerate the recordings deliberately: `python -m replay.golden --write`.

The golden is also replayed in subprocesses under other OpenBLAS kernels and with numpy's
AVX-512 paths disabled, and a changed model coefficient must be caught.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from planner.horizon import StepInput
from replay.golden import GOLDEN_SCENARIOS, golden_path
from replay.replayer import Outcome, check_solve, recorded_solves, replay_file

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
@pytest.mark.parametrize("name", GOLDEN_SCENARIOS)
def test_golden_recording_replays_with_no_step_diverged(
        name: str, record_property: Any) -> None:
    path = golden_path(name)
    assert path.is_file(), f"{path} is missing: regenerate with `python -m replay.golden --write`"
    summary = replay_file(path, jobs=2)
    assert summary.complete_file
    assert len(summary.verdicts) > 10
    problems = [f"{v.solve.name}: {v.detail}" for v in summary.divergences]
    assert not problems, (
        f"{name}: the planner's behaviour changed at {problems[0]} ({len(problems)} solves "
        "diverged); if that is intended, regenerate with `python -m replay.golden --write`")
    counts = summary.counts()
    # Offline solves are not cut short by the clock: each is reproduced or equivalent.
    assert counts[Outcome.DIVERGED] == 0
    assert counts[Outcome.IDENTICAL] + counts[Outcome.EQUIVALENT] == len(summary.verdicts)
    record_property("verdicts", json.dumps(counts))
    print(f"\ngolden {name}: {counts} ({len(summary.alternative_optima)} alternative optima)")


def _avx512_dispatch_targets() -> list[str]:
    """numpy's dispatched SIMD targets that use AVX-512 (named per numpy version)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__
    except ImportError:  # numpy < 2
        from numpy.core._multiarray_umath import __cpu_dispatch__  # type: ignore[no-redef]
    # numpy >= 2.4: X86_V4, AVX512_ICL, AVX512_SPR; before: AVX512F, AVX512_SKX, ...
    return [t for t in __cpu_dispatch__ if "AVX512" in t or t == "X86_V4"]


_REPLAY_AND_REPORT = """
import json, sys
from replay.environment import environment
from replay.replayer import replay_file
s = replay_file(sys.argv[1], jobs=2)
env = environment()
print(json.dumps({"counts": s.counts(), "blas": env["blas"], "simd": env["numpy_simd"],
                  "diverged": [v.solve.name + ": " + v.detail for v in s.divergences]}))
"""

KERNELS = {
    "openblas-sandybridge": {"OPENBLAS_CORETYPE": "Sandybridge"},
    "openblas-haswell": {"OPENBLAS_CORETYPE": "Haswell"},
    "numpy-no-avx512": {"NPY_DISABLE_CPU_FEATURES": " ".join(_avx512_dispatch_targets())},
}
"""Environments the golden must replay in with no step diverged (issue: recordings are
made on one machine and replayed on others). The numpy variant disables every
AVX-512 dispatch target this numpy has (on a CPU without AVX-512 they are not used
anyway, and the variable then changes nothing)."""


@pytest.mark.slow
@pytest.mark.integration
@pytest.mark.parametrize("kernel", sorted(KERNELS))
def test_the_golden_replays_under_other_blas_kernels_and_simd_paths(
        kernel: str, record_property: Any) -> None:
    extra = KERNELS[kernel]
    env = {**os.environ, **extra}
    proc = subprocess.run([sys.executable, "-c", _REPLAY_AND_REPORT,
                           str(golden_path("paper-2d"))], capture_output=True, text=True,
                          env=env, cwd=ROOT, timeout=600)
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    # The variable took effect in the child.
    if "OPENBLAS_CORETYPE" in extra:
        assert extra["OPENBLAS_CORETYPE"] in out["blas"], out["blas"]
    else:
        for target in extra["NPY_DISABLE_CPU_FEATURES"].split():
            assert target not in out["simd"].split("dispatch")[1], out["simd"]
    assert out["counts"]["diverged"] == 0, out["diverged"]
    assert sum(out["counts"].values()) == len(list(recorded_solves(golden_path("paper-2d"))))
    record_property("verdicts", json.dumps(out["counts"]))
    print(f"\npaper-2d under {kernel} ({out['blas'][:40]}...): {out['counts']}")


def fewer_speed_sides(inp: StepInput) -> StepInput:
    """The speed polygon with 12 sides in place of the recorded 16 (a model coefficient)."""
    return dataclasses.replace(inp, options=dataclasses.replace(inp.options, speed_sides=12))


def test_a_changed_model_coefficient_diverges_on_the_golden() -> None:
    path = golden_path("paper-2d")
    solves = list(itertools.islice(recorded_solves(path), 8))  # every UAV's first steps
    assert solves[0].inp.options.speed_sides != 12
    verdicts = [check_solve(s, alter=fewer_speed_sides) for s in solves]
    diverged = [v for v in verdicts if v.outcome is Outcome.DIVERGED]
    assert diverged, [v.detail for v in verdicts]
    first = diverged[0].solve
    assert diverged[0].solve.name == f"{first.uav_id} step {first.step} (t = {first.t_s:g} s)"
    # Mostly the recorded plan breaks the smaller speed polygon's rows.
    assert any("not a solution of the re-built model" in v.detail for v in diverged), \
        [v.detail for v in diverged[:3]]
