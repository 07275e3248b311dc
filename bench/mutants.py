"""Named mutants of the planner's safety net: each must make the fast planner tests fail.

Each mutant is one deliberate bug, written as an exact source replacement, applied
to a fresh copy of the repository (``git ls-files``) in a temporary directory;
the fast planner tests then run in that copy and must fail. A replacement whose
original text is no longer in the source fails loudly: the mutant must be
brought up to date with the code, not silently skipped.

    .venv/bin/python bench/mutants.py [--only NAME ...] [--tests PATH ...] [--json OUT]

Prints a table (mutant, killed, by which test, seconds) and writes JSON (default
bench/results/mutants.json). Exit status 1 when a mutant survives.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

FAST_TESTS = (
    "tests/test_resorts.py",
    "tests/test_horizon_step.py",
    "tests/test_horizon_property.py",
    "tests/test_horizon_limits.py",
)
"""The fast planner subset (about 30 s on one core) that has to catch every mutant."""


@dataclass(frozen=True)
class Mutant:
    name: str
    path: str
    old: str
    new: str
    why: str


MUTANTS = (
    Mutant(
        "brake-sign", "planner/horizon/brake.py",
        "    return -v * (min(a_lim, speed / dt) / speed)",
        "    return v * (min(a_lim, speed / dt) / speed)",
        "the brake accelerates along the velocity instead of against it",
    ),
    Mutant(
        "corridor-without-obstacles", "planner/horizon/corridor.py",
        "    n_s = faces.k.size\n",
        "    faces = CorridorFaces(faces.k[:0], faces.a[:0], faces.b0[:0], faces.b1[:0])\n"
        "    n_s = faces.k.size\n",
        "the corridor QP is given no obstacle or UAV faces at all",
    ),
    Mutant(
        "inter-sample-avoidance", "planner/horizon/separation.py",
        "    for end in (0, 1):\n        _add_end_rows(",
        "    for end in (1,):\n        _add_end_rows(",
        "a segment's face binds only its far end: samples avoid obstacles, segments may not",
    ),
    Mutant(
        "big-M-sign", "planner/horizon/separation.py",
        "vals = np.column_stack([f.a[tr], -Mv[tr], np.ones(int(tr.sum()))])",
        "vals = np.column_stack([f.a[tr], Mv[tr], np.ones(int(tr.sum()))])",
        "the big-M term of the avoidance rows has the wrong sign (every face relaxed)",
    ),
)


def _copy_repo(dest: Path) -> None:
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for rel in filter(None, files):
        src = ROOT / rel
        if src.is_file():
            (dest / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest / rel)


def _apply(copy: Path, m: Mutant) -> None:
    target = copy / m.path
    text = target.read_text()
    count = text.count(m.old)
    if count != 1:
        raise SystemExit(f"mutant {m.name}: its original text occurs {count} times in "
                         f"{m.path} (expected once): update bench/mutants.py")
    target.write_text(text.replace(m.old, m.new))


def _run_tests(copy: Path, tests: tuple[str, ...]) -> tuple[int, str, float]:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    t0 = time.perf_counter()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
         "--hypothesis-profile", "mutation", *tests],
        cwd=copy, env=env, capture_output=True, text=True)
    return proc.returncode, proc.stdout, time.perf_counter() - t0


def _first_failure(out: str) -> str:
    found = re.search(r"^FAILED (\S+)", out, re.MULTILINE)
    return found.group(1) if found else ""


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", nargs="*", help="mutant names to run (default: all)")
    ap.add_argument("--tests", nargs="*", default=list(FAST_TESTS),
                    help="pytest arguments selecting the tests (default: the fast subset)")
    ap.add_argument("--json", type=Path, default=ROOT / "bench" / "results" / "mutants.json")
    args = ap.parse_args(argv)
    chosen = [m for m in MUTANTS if not args.only or m.name in args.only]
    if args.only and len(chosen) != len(args.only):
        known = ", ".join(m.name for m in MUTANTS)
        raise SystemExit(f"--only: unknown mutant name (known: {known})")
    rows = []
    with tempfile.TemporaryDirectory(prefix="skein-mutants-") as tmp:
        base = Path(tmp) / "repo"
        base.mkdir()
        _copy_repo(base)
        # The copy is what the tests import (not the installed package).
        check = subprocess.run([sys.executable, "-c", "import planner; print(planner.__file__)"],
                               cwd=base, capture_output=True, text=True, check=True)
        if not check.stdout.strip().startswith(str(base)):
            raise SystemExit(f"the copy's planner is not the one imported: {check.stdout}")
        tests = tuple(args.tests)
        rc, out, secs = _run_tests(base, tests)
        if rc != 0:
            raise SystemExit(f"the fast tests fail without any mutant:\n{out[-3000:]}")
        print(f"{'unmutated':28s} {'passes':8s} {secs:6.1f} s")
        for m in chosen:
            copy = Path(tmp) / m.name
            shutil.copytree(base, copy)
            _apply(copy, m)
            rc, out, secs = _run_tests(copy, tests)
            killed = rc != 0
            by = _first_failure(out)
            rows.append({"mutant": m.name, "file": m.path, "why": m.why, "killed": killed,
                         "killed_by": by, "seconds": round(secs, 1)})
            print(f"{m.name:28s} {'killed' if killed else 'SURVIVED':8s} {secs:6.1f} s  {by}")
            shutil.rmtree(copy)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({"tests": list(tests), "mutants": rows}, indent=2))
    survived = [r["mutant"] for r in rows if not r["killed"]]
    if survived:
        print(f"survived: {', '.join(survived)}")
        return 1
    print(f"all {len(rows)} mutants killed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
